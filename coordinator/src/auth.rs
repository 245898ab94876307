//! Who said what: the coordinator seals everything it tells the cells with its signing key (the trust root
//! the cells pin for bundles too), and believes a cell's message only when it is sealed by the key that cell
//! is enrolled with, on that cell's own key expression, fresh and not replayed (see
//! [`swab_common::proto::seal`]). What the body says about its sender is checked against the seal too.

use std::sync::Mutex;

use swab_common::proto::{self, ReplayGuard, Seal, SealContext, Sealer};
use zenoh::bytes::ZBytes;

use crate::core::{lock, now_ms};
use crate::{CoordError, Store};

/// The coordinator's sealer and its replay guard over what the cells send.
pub(crate) struct Auth {
    sealer: Sealer,
    guard: Mutex<ReplayGuard>,
}

impl Auth {
    pub(crate) fn new(sealer: Sealer) -> Self {
        Auth { sealer, guard: Mutex::new(ReplayGuard::default()) }
    }

    /// The seal attachment of `payload` for `context`, and its sequence number.
    pub(crate) fn seal(&self, context: SealContext<'_>, payload: &[u8]) -> (Vec<u8>, u64) {
        self.sealer.seal(context, payload, now_ms())
    }

    /// Checks that `payload` on `context` was sealed by the key `plant/cell` is enrolled with, and is neither
    /// a replay nor out of the clock window.
    pub(crate) fn check_cell_seal(
        &self,
        store: &Mutex<Store>,
        plant: &str,
        cell: &str,
        context: SealContext<'_>,
        attachment: Option<&ZBytes>,
        payload: &[u8],
    ) -> Result<Seal, CoordError> {
        let bytes = attachment.map(|a| a.to_bytes());
        let seal = proto::unseal(bytes.as_deref(), context, payload)?;
        let enrolled = lock(store)
            .enrolled_key(plant, cell)?
            .ok_or_else(|| CoordError::NotEnrolled { plant: plant.into(), cell: cell.into() })?;
        seal.expect_signer(&enrolled)?;
        lock(&self.guard).check(&seal, context, now_ms())?;
        Ok(seal)
    }
}

impl Auth {
    /// The enrolled operator who sealed the API query `payload` on `key`; the query must be fresh.
    pub(crate) fn operator(
        &self,
        store: &Mutex<Store>,
        key: &str,
        attachment: Option<&ZBytes>,
        payload: &[u8],
    ) -> Result<String, CoordError> {
        let bytes = attachment.map(|a| a.to_bytes());
        let context = SealContext::Query(key);
        let seal = proto::unseal(bytes.as_deref(), context, payload).map_err(|e| match e {
            proto::SealError::Missing => CoordError::NotOperator(
                "the command is unsigned: it changes the fleet, so it must be sealed by an enrolled operator's key \
                 (swabctl: [ctl] operator_key; enrol it with `swab-coordinator operators enroll NAME --key FILE.pub`)"
                    .into(),
            ),
            e => e.into(),
        })?;
        let name = lock(store).operator_with_key(&seal.signer)?.ok_or_else(|| {
            CoordError::NotOperator(format!(
                "key {} is not an enrolled operator's (swab-coordinator operators enroll NAME --key FILE.pub)",
                seal.signer_id()
            ))
        })?;
        lock(&self.guard).check_once(&seal, now_ms())?;
        Ok(name)
    }
}

/// Refuses a message whose body names another plant or cell than the key it arrived on (and was sealed for).
pub(crate) fn same_cell(what: &str, key: (&str, &str), body: (&str, &str)) -> Result<(), CoordError> {
    if key == body {
        Ok(())
    } else {
        Err(CoordError::Impersonation(format!(
            "a {what} sealed by {}/{} claims to be from {}/{}",
            key.0, key.1, body.0, body.1
        )))
    }
}
