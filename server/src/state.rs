//! State shared by the service handlers.

use std::collections::HashSet;
use std::sync::{Arc, Mutex};

use tokio::sync::{Notify, watch};

use crate::auth::token_hash;
use crate::config::Config;
use crate::error::{Error, Result};
use crate::store::{Store, Uploader};

/// Identity of an upload in progress.
#[derive(Debug, Clone, PartialEq, Eq, Hash)]
pub struct UploadKey {
    /// Who uploads.
    pub uploader: Uploader,
    /// Content hash.
    pub sha256: String,
    /// Kind value.
    pub kind: i32,
    /// Round.
    pub round_id: i64,
}

/// Everything a handler needs; cheap to clone.
#[derive(Debug, Clone)]
pub struct ServerState {
    /// Database.
    pub store: Store,
    /// Settings.
    pub config: Arc<Config>,
    /// SHA-256 of the admin token.
    pub admin_token_hash: [u8; 32],
    /// SHA-256 of the enrollment key.
    pub enrollment_key_hash: [u8; 32],
    /// Woken when work may have become available (items queued, given back,
    /// rounds moved), so `Subscribe` streams look again at once.
    pub work_changed: Arc<Notify>,
    /// Becomes true when the server shuts down, ending open streams.
    pub shutdown: watch::Receiver<bool>,
    active_uploads: Arc<Mutex<HashSet<UploadKey>>>,
}

impl ServerState {
    /// State over an opened store.
    pub fn new(store: Store, config: Config, shutdown: watch::Receiver<bool>) -> Self {
        Self {
            store,
            admin_token_hash: token_hash(&config.admin_token),
            enrollment_key_hash: token_hash(&config.enrollment_key),
            config: Arc::new(config),
            work_changed: Arc::new(Notify::new()),
            shutdown,
            active_uploads: Arc::new(Mutex::new(HashSet::new())),
        }
    }

    /// Claims an upload key for the life of the guard: two streams writing
    /// the same staged upload at once would interleave chunks.
    pub fn claim_upload(&self, key: UploadKey) -> Result<UploadClaim> {
        let mut active = self
            .active_uploads
            .lock()
            .map_err(|_| Error::Internal("upload registry poisoned".into()))?;
        if !active.insert(key.clone()) {
            return Err(Error::Aborted(format!(
                "an upload of {} is already in progress",
                key.sha256
            )));
        }
        Ok(UploadClaim {
            key,
            active: Arc::clone(&self.active_uploads),
        })
    }
}

/// Releases an upload key when dropped.
#[derive(Debug)]
pub struct UploadClaim {
    key: UploadKey,
    active: Arc<Mutex<HashSet<UploadKey>>>,
}

impl Drop for UploadClaim {
    fn drop(&mut self) {
        if let Ok(mut active) = self.active.lock() {
            active.remove(&self.key);
        }
    }
}
