//! The robot while it works through a round, and what every step needs from it: the item's
//! inputs and parameters, downloads, uploads and files in the round directory.

use std::path::PathBuf;
use std::sync::Arc;

use parl_dat::ParameterSetKind;
use parl_dat::checkpoint::{ParameterSet, validate_safetensors};
use parl_proto::v1::{self as pb, ArtifactKind};

use crate::connection::Connection;
use crate::pipeline::generator::PairSource;
use crate::pipeline::progress::Progress;
use crate::pipeline::{PipelineConfig, PipelineError, Prepared, Transfer, io};
use crate::transfer::{download_to_file, sha256_file, upload_file};

/// What finishing an item takes after its handler ran.
#[derive(Debug)]
pub enum Finish {
    /// CompleteWork with these outputs and result.
    Complete {
        /// Artifact ids.
        outputs: Vec<String>,
        /// Result object.
        result: serde_json::Value,
    },
    /// The handler already answered (SubmitLabels completes the item).
    Answered,
}

/// The robot while it works through a round.
#[derive(Debug)]
pub struct Worker<'a> {
    /// Its connection.
    pub conn: &'a Connection,
    /// Its name (log lines).
    pub name: String,
    /// Its settings.
    pub cfg: PipelineConfig,
    /// The round's config.
    pub round: pb::RoundConfig,
    /// The round's networks.
    pub model: Arc<parl_dat::Config>,
    /// The round directory.
    pub dir: PathBuf,
    /// What is done so far.
    pub progress: Progress,
    /// Local IL and the data.
    pub local: Prepared,
    /// Generator training pairs, built on first use.
    pub pairs: Option<Arc<PairSource>>,
}

impl Worker<'_> {
    /// The first input of an item, or a permanent error naming what it should be.
    pub(crate) fn first_input(item: &pb::WorkItem, what: &str) -> Result<String, PipelineError> {
        item.inputs
            .first()
            .cloned()
            .ok_or_else(|| PipelineError::BadItem {
                work_id: item.id,
                problem: format!("no input: the item needs {what}"),
            })
    }

    /// A `u64` parameter of the item, or `default`.
    pub(crate) fn u64_param(
        item: &pb::WorkItem,
        name: &str,
        default: u64,
    ) -> Result<u64, PipelineError> {
        if item.params_json.trim().is_empty() {
            return Ok(default);
        }
        let params: serde_json::Value =
            serde_json::from_str(&item.params_json).map_err(|e| PipelineError::BadItem {
                work_id: item.id,
                problem: format!("params_json: {e}"),
            })?;
        match params.get(name) {
            None => Ok(default),
            Some(v) => v.as_u64().ok_or_else(|| PipelineError::BadItem {
                work_id: item.id,
                problem: format!("params_json.{name} is {v}, need a non-negative integer"),
            }),
        }
    }

    /// Downloads an input artifact into the round's `downloads/` and records
    /// it. One already there (the image sets a robot labelled come back as
    /// its rehearsal sets) is used as it is once its bytes still hash to
    /// `sha256`: content-addressed, it cannot have changed on the server.
    pub(crate) async fn download(
        &mut self,
        sha256: &str,
        ext: &str,
    ) -> Result<PathBuf, PipelineError> {
        let dir = self.dir.join("downloads");
        std::fs::create_dir_all(&dir).map_err(io(&dir))?;
        let path = dir.join(format!("{sha256}.{ext}"));
        if path.exists()
            && let Ok((held, _)) = sha256_file(&path).await
            && held == sha256
        {
            return Ok(path);
        }
        let info = download_to_file(self.conn, sha256, &path).await?;
        self.progress.downloads.push(Transfer {
            kind: info.kind().as_str_name().to_owned(),
            sha256: info.sha256,
            size: info.size,
        });
        Ok(path)
    }

    /// A downloaded safetensors input checked against the round's shapes of
    /// `set`; a mismatch is a permanent error naming the file.
    pub(crate) async fn download_parameters_for(
        &mut self,
        item: &pb::WorkItem,
        sha256: &str,
        set: ParameterSetKind,
    ) -> Result<ParameterSet, PipelineError> {
        let path = self.download(sha256, "safetensors").await?;
        let bytes = std::fs::read(&path).map_err(io(&path))?;
        let specs = self.model.tensor_specs(set)?;
        validate_safetensors(&specs, &bytes).map_err(|e| PipelineError::BadItem {
            work_id: item.id,
            problem: format!("input {sha256} ({}): {e}", path.display()),
        })
    }

    /// Uploads a file for the round and records it.
    pub(crate) async fn upload(
        &mut self,
        path: &std::path::Path,
        kind: ArtifactKind,
    ) -> Result<String, PipelineError> {
        let response = upload_file(self.conn, path, kind, self.cfg.round_id).await?;
        let info = response.artifact.unwrap_or_default();
        tracing::info!(robot = %self.name, kind = kind.as_str_name(), size = info.size, "uploaded");
        self.progress.uploads.push(Transfer {
            kind: kind.as_str_name().to_owned(),
            sha256: info.sha256.clone(),
            size: info.size,
        });
        Ok(info.sha256)
    }

    /// Writes `bytes` into the round directory.
    pub(crate) fn write(&self, file: &str, bytes: &[u8]) -> Result<PathBuf, PipelineError> {
        let path = self.dir.join(file);
        std::fs::write(&path, bytes).map_err(io(&path))?;
        Ok(path)
    }
}
