#!/usr/bin/env bash
# Writes Foxglove's published JSON Schemas (the npm package @foxglove/schemas) to DIR, one file per message
# (Grid.json, FrameTransforms.json, Log.json, ...), for the recording test:
#   bench/foxglove_schemas.sh target/foxglove-schemas
#   SWAB_FOXGLOVE_SCHEMAS=target/foxglove-schemas cargo test -p swab-agent --test it record_foxglove
# Needs node and npm. Nothing of the package is kept in the repository.
set -euo pipefail
out="${1:?usage: $0 DIR}"
version="${FOXGLOVE_SCHEMAS_VERSION:-2.1.0}"
work="$(mktemp -d)"
trap 'rm -rf "$work"' EXIT
npm install --silent --no-audit --no-fund --prefix "$work" "@foxglove/schemas@$version" >/dev/null
mkdir -p "$out"
OUT="$(cd "$out" && pwd)" node -e '
const s = require(process.argv[1] + "/node_modules/@foxglove/schemas/jsonschema");
const fs = require("fs");
for (const [name, schema] of Object.entries(s)) {
  fs.writeFileSync(`${process.env.OUT}/${name}.json`, JSON.stringify(schema, null, 2) + "\n");
}
console.log(`${Object.keys(s).length} schemas of @foxglove/schemas@'"$version"' in ${process.env.OUT}`);
' "$work"
