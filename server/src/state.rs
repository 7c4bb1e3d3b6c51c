//! State shared by the service handlers.

use std::collections::{HashMap, HashSet};
use std::sync::{Arc, Mutex};
use std::time::Duration;

use parl_proto::v1::ArtifactKind;
use tokio::sync::{Notify, watch};

use crate::auth::token_hash;
use crate::config::Config;
use crate::domain::RoundConfig;
use crate::error::{Error, Result};
use crate::metrics::Metrics;
use crate::peers::RegisterLimit;
use crate::sessions::Sessions;
use crate::store::{Store, Uploader};
use crate::transfer_slots::{SlotRules, TransferSlots};
use crate::validate::ModelSpecs;

/// Identity of an upload in progress.
#[derive(Debug, Clone, PartialEq, Eq, Hash)]
pub struct UploadKey {
    /// Who uploads.
    pub uploader: Uploader,
    /// Content hash.
    pub sha256: String,
    /// Kind.
    pub kind: ArtifactKind,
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
    /// Open streams per robot (limit, revocation).
    pub sessions: Sessions,
    /// Uploads moving bytes at once (see [`TransferSlots`]).
    pub upload_slots: TransferSlots,
    /// Downloads moving bytes at once.
    pub download_slots: TransferSlots,
    active_uploads: Arc<Mutex<HashSet<UploadKey>>>,
    /// `Register` calls admitted per peer.
    pub register_limit: RegisterLimit,
    /// What `--metrics-listen` serves.
    pub metrics: Arc<Metrics>,
    /// `Config::model_specs`, for uploads outside any round.
    unrounded_specs: Arc<ModelSpecs>,
    /// Each round's required tensors, derived from its model preset on first use.
    round_specs: Arc<Mutex<HashMap<i64, Arc<ModelSpecs>>>>,
}

fn transfer_slots(config: &Config) -> TransferSlots {
    let limits = &config.limits;
    TransferSlots::new(SlotRules {
        slots: limits.active_transfers,
        idle: Duration::from_millis(limits.transfer_idle_ms),
        per_robot: limits.transfer_slots_per_robot,
        min_bytes_per_s: limits.min_transfer_bytes_per_s,
        rate_window: Duration::from_millis(limits.transfer_rate_window_ms),
    })
}

impl ServerState {
    /// State over an opened store.
    pub fn new(store: Store, config: Config, shutdown: watch::Receiver<bool>) -> Self {
        Self {
            store,
            admin_token_hash: token_hash(&config.admin_token),
            enrollment_key_hash: token_hash(&config.enrollment_key),
            register_limit: RegisterLimit::new(config.limits.register_per_minute),
            metrics: Arc::new(Metrics::new()),
            unrounded_specs: Arc::new(config.model_specs.clone()),
            sessions: Sessions::new(config.limits.max_streams_per_robot),
            upload_slots: transfer_slots(&config),
            download_slots: transfer_slots(&config),
            config: Arc::new(config),
            work_changed: Arc::new(Notify::new()),
            shutdown,
            active_uploads: Arc::new(Mutex::new(HashSet::new())),
            round_specs: Arc::new(Mutex::new(HashMap::new())),
        }
    }

    /// The tensors a safetensors upload to `round_id` must hold: those of the round's model
    /// preset and resolution, or the configured `model_specs` outside a round (id 0).
    pub async fn model_specs(&self, round_id: i64) -> Result<Arc<ModelSpecs>> {
        if round_id == 0 {
            return Ok(Arc::clone(&self.unrounded_specs));
        }
        if let Some(specs) = self.cached_round_specs(round_id)? {
            return Ok(specs);
        }
        let row = self
            .store
            .get_round(round_id)
            .await?
            .ok_or_else(|| Error::NotFound(format!("round {round_id}")))?;
        let config: RoundConfig = serde_json::from_str(&row.config_json)
            .map_err(|e| Error::Internal(format!("round {round_id} config: {e}")))?;
        let specs = round_model_specs(&config)
            .await?
            .map_err(|e| Error::FailedPrecondition(format!("round {round_id} model: {e}")))?;
        self.remember_round_specs(round_id, specs)
    }

    /// Caches a round's required tensors (computed when the round starts).
    pub fn remember_round_specs(
        &self,
        round_id: i64,
        specs: ModelSpecs,
    ) -> Result<Arc<ModelSpecs>> {
        let specs = Arc::new(specs);
        self.round_specs
            .lock()
            .map_err(|_| Error::Internal("model specs cache poisoned".into()))?
            .insert(round_id, Arc::clone(&specs));
        Ok(specs)
    }

    fn cached_round_specs(&self, round_id: i64) -> Result<Option<Arc<ModelSpecs>>> {
        Ok(self
            .round_specs
            .lock()
            .map_err(|_| Error::Internal("model specs cache poisoned".into()))?
            .get(&round_id)
            .cloned())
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

/// The tensors of a round's model preset at its resolution, or why the networks cannot take
/// them. Instantiating the networks allocates their weights, so it runs off the async threads.
pub async fn round_model_specs(config: &RoundConfig) -> Result<Result<ModelSpecs, String>> {
    let (preset, policy, h, w) = (
        config.model_preset.clone(),
        config.policy_preset.clone(),
        config.image_height,
        config.image_width,
    );
    tokio::task::spawn_blocking(move || ModelSpecs::for_model(&preset, &policy, h, w))
        .await
        .map_err(|e| Error::Internal(format!("model specs task: {e}")))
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
