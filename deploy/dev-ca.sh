#!/usr/bin/env bash
# Development PKI for a Swabfleet deployment (NOT for production: keys are unencrypted).
#
#   deploy/dev-ca.sh OUTDIR [PLANT:CELL ...]       (default cells: plant-a:cell-1 plant-a:cell-2)
#
# Makes, in OUTDIR (reusing an existing ca.pem/ca.key, so cells can be added later):
#   ca.pem, ca.key                        the development CA (ECDSA P-256, 10 years)
#   plant-router-<plant>.{pem,key}        each plant's zenohd: server cert (SAN localhost, 127.0.0.1,
#                                         plant-router, <plant>-router) and client cert towards the
#                                         enterprise router, CN router:plant:<plant>
#   enterprise-router.{pem,key}           enterprise zenohd, CN router:enterprise
#   coordinator.{pem,key}                 CN coordinator: the only subject the ACLs let put bundles
#   operator.{pem,key}                    CN operator: swabctl
#   cell-<plant>-<cell>.{pem,key}         CN cell:<plant>:<cell>: the ACLs let it put only on swab/<plant>/<cell>/**
#   bundle-signing.key, bundle-signing.pub  the coordinator's ed25519 pair (signs bundles, seals messages),
#                                         as the code reads it: 32-byte secret seed / public key in hex
#   cell-<plant>-<cell>.identity.{key,pub}  each cell's ed25519 identity pair (seals its messages; the
#                                         coordinator enrols the .pub)
#   inventory.toml                        every plant and cell issued so far in OUTDIR, for
#                                         `swab-coordinator deploy routers --inventory OUTDIR/inventory.toml`
#                                         (the routers' ACLs name clients by these common names)
set -euo pipefail

if [[ $# -lt 1 ]]; then
    echo "usage: $0 OUTDIR [PLANT:CELL ...]" >&2
    exit 2
fi
out=$1
shift
cells=("$@")
if [[ ${#cells[@]} -eq 0 ]]; then
    cells=(plant-a:cell-1 plant-a:cell-2)
fi
# Identifiers as the wire allows them (common::proto::validate_id).
id_re='^[A-Za-z0-9.-][A-Za-z0-9_.-]{0,63}$'
for pc in "${cells[@]}"; do
    plant=${pc%%:*}
    cell=${pc#*:}
    if [[ "$pc" != *:* || ! "$plant" =~ $id_re || ! "$cell" =~ $id_re ]]; then
        echo "bad PLANT:CELL '$pc': ids are 1-64 of [A-Za-z0-9_.-], not starting with '_'" >&2
        exit 2
    fi
done

command -v openssl >/dev/null || { echo "openssl is required" >&2; exit 1; }
mkdir -p "$out"
cd "$out"
umask 077
tmp=$(mktemp -d)
trap 'rm -rf "$tmp"' EXIT

if [[ ! -f ca.key || ! -f ca.pem ]]; then
    openssl genpkey -algorithm EC -pkeyopt ec_paramgen_curve:P-256 -out ca.key 2>/dev/null
    cat >"$tmp/ca.ext" <<EXT
basicConstraints = critical, CA:TRUE, pathlen:0
keyUsage = critical, keyCertSign, cRLSign
subjectKeyIdentifier = hash
EXT
    openssl req -new -x509 -key ca.key -out ca.pem -days 3650 -subj "/O=Swabfleet dev/CN=Swabfleet dev CA" \
        -extensions v3_ca -config <(printf '[req]\ndistinguished_name=dn\n[dn]\n[v3_ca]\n'; cat "$tmp/ca.ext")
fi

# leaf NAME CN [SAN]: NAME.key (PKCS#8 PEM) and NAME.pem signed by the CA, usable as TLS server and client.
leaf() {
    local name=$1 cn=$2 san=${3:-}
    openssl genpkey -algorithm EC -pkeyopt ec_paramgen_curve:P-256 -out "$name.key" 2>/dev/null
    openssl req -new -key "$name.key" -out "$tmp/$name.csr" -subj "/O=Swabfleet dev/CN=$cn"
    {
        echo "basicConstraints = critical, CA:FALSE"
        echo "keyUsage = critical, digitalSignature, keyEncipherment"
        echo "extendedKeyUsage = serverAuth, clientAuth"
        echo "authorityKeyIdentifier = keyid"
        [[ -n "$san" ]] && echo "subjectAltName = $san"
    } >"$tmp/$name.ext"
    openssl x509 -req -in "$tmp/$name.csr" -CA ca.pem -CAkey ca.key -CAcreateserial -out "$name.pem" \
        -days 825 -sha256 -extfile "$tmp/$name.ext" 2>/dev/null
}

# Every cell issued in OUTDIR so far, this run's included (cells can be added later).
touch cells.list
printf '%s\n' "${cells[@]}" >>cells.list
sort -u cells.list -o cells.list
mapfile -t all_cells <cells.list
mapfile -t plants < <(printf '%s\n' "${all_cells[@]}" | cut -d: -f1 | sort -u)

for plant in "${plants[@]}"; do
    leaf "plant-router-$plant" "router:plant:$plant" \
        "DNS:localhost, DNS:plant-router, DNS:$plant-router, IP:127.0.0.1, IP:::1"
done
leaf enterprise-router "router:enterprise" "DNS:localhost, DNS:enterprise-router, IP:127.0.0.1, IP:::1"
leaf coordinator "coordinator"
leaf operator "operator"
for pc in "${cells[@]}"; do
    leaf "cell-${pc%%:*}-${pc#*:}" "cell:${pc%%:*}:${pc#*:}"
done

# ed25519 pairs as the code reads them: the last 32 bytes of the PKCS#8 (private) and SPKI (public) DER
# encodings of an ed25519 key are the raw seed and public key. `pair NAME WHAT` makes NAME.key and NAME.pub
# unless NAME.key exists.
pair() {
    local name=$1 what=$2
    [[ -f "$name.key" ]] && return 0
    openssl genpkey -algorithm ed25519 -out "$tmp/$name.pem"
    local seed pub
    seed=$(openssl pkey -in "$tmp/$name.pem" -outform DER | tail -c 32 | od -An -v -tx1 | tr -d ' \n')
    pub=$(openssl pkey -in "$tmp/$name.pem" -pubout -outform DER | tail -c 32 | od -An -v -tx1 | tr -d ' \n')
    printf '# swabfleet ed25519 signing key (secret seed, hex): %s, made by dev-ca.sh\n%s\n' "$what" "$seed" >"$name.key"
    printf '# swabfleet ed25519 public key (hex): %s, made by dev-ca.sh\n%s\n' "$what" "$pub" >"$name.pub"
    chmod 600 "$name.key"
}
# The coordinator's key: signs bundles and seals everything the coordinator says; the cells pin its .pub.
pair bundle-signing "the coordinator (bundles and message seals)"
# Each cell's identity: seals everything the cell says; enrol its .pub with
# `swab-coordinator cells enroll PLANT CELL --key cell-PLANT-CELL.identity.pub`.
for pc in "${cells[@]}"; do
    pair "cell-${pc%%:*}-${pc#*:}.identity" "cell ${pc%%:*}/${pc#*:}"
done
# The inventory the router configs are rendered from: every plant and cell with a certificate here.
{
    echo "# Made by deploy/dev-ca.sh: the plants and cells issued certificates in this folder."
    echo "# Render the routers' configs: swab-coordinator deploy routers --inventory inventory.toml --out zenohd"
    echo "tls_dir = \"/etc/swabfleet/tls\""
    echo
    echo "[enterprise]"
    echo "host = \"enterprise-router\""
    for plant in "${plants[@]}"; do
        echo
        echo "[[plants]]"
        echo "id = \"$plant\""
        list=$(printf '%s\n' "${all_cells[@]}" | awk -F: -v p="$plant" '$1 == p { printf "%s\"%s\"", sep, $2; sep = ", " }')
        echo "cells = [$list]"
    done
} >inventory.toml
chmod 644 ./*.pem ./*.pub inventory.toml cells.list
rm -f ca.srl
echo "development PKI in $(pwd): CA, routers, coordinator, operator, ${#cells[@]} cell(s) with identity pairs, bundle-signing pair"
