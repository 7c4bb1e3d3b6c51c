//! The shared generator encoder E: the cloud's seeded initial E_0, and
//! E_{s+1} = FedAvg of the robots' updates of sub-round s weighted by the
//! samples each trained on (design step 2).

use candle_core::Device;
use candle_nn::VarMap;
use parl_dat::checkpoint::{parameters_of, to_safetensors_bytes};
use parl_dat::generator::Encoder;
use parl_dat::init::seeded_var_builder;
use parl_proto::v1::ArtifactKind;

use crate::domain::{WorkKind, WorkState};

use super::inputs::{
    blob, json_of, optional_output_of_kind, output_of_kind, parameters, stored, worker,
};
use super::{CloudError, CloudResult, blocking, model_config, publish, seed};
use crate::domain::RoundConfig;
use crate::round::lifecycle::{RoundView, advance_round_with_work};
use crate::round::stage::Stage;
use crate::round::strategy::{stage_work, sub_round_work};
use crate::state::ServerState;
use crate::store::WorkRow;

/// The safetensors bytes of the round's seeded initial encoder.
pub fn initial_encoder_bytes(config: &RoundConfig, round_id: i64) -> CloudResult<Vec<u8>> {
    let model = model_config(config)?;
    let vars = VarMap::new();
    Encoder::new(
        &model.generator,
        seeded_var_builder(&vars, seed(round_id, "initial encoder"), &Device::Cpu),
    )?;
    Ok(to_safetensors_bytes(&parameters_of(&vars)?)?)
}

/// The encoder sub-round 0 starts from: the round's first SHARED_ENCODER
/// (one an operator published for the round, or the initial one stored by
/// an earlier attempt), else the seeded initial encoder, published now.
pub async fn ensure_initial_encoder(
    state: &ServerState,
    round_id: i64,
    config: &RoundConfig,
) -> CloudResult<String> {
    if let Some(first) = stored(&state.store, round_id, ArtifactKind::SharedEncoder).await? {
        return Ok(first);
    }
    let config = config.clone();
    let bytes = blocking(state, "initial_encoder", move || {
        initial_encoder_bytes(&config, round_id)
    })
    .await?;
    let shas = publish(state, round_id, vec![(ArtifactKind::SharedEncoder, bytes)]).await?;
    let sha = shas
        .into_iter()
        .next()
        .ok_or_else(|| CloudError::Task("no initial encoder stored".into()))?;
    tracing::info!(round = round_id, sha256 = %sha, "initial shared encoder published");
    Ok(sha)
}

/// One robot's encoder update and the samples it trained on.
struct Update {
    robot: i64,
    bytes: Vec<u8>,
    samples: u64,
}

/// The sub-round's updates. An item completed with no ENCODER_UPDATE and
/// `{"samples": 0}` is a robot that trains no generator (docs/round.md): it
/// adds no update.
async fn sub_round_updates(
    state: &ServerState,
    round_id: i64,
    items: &[&WorkRow],
) -> CloudResult<Vec<Update>> {
    let mut updates = Vec::with_capacity(items.len());
    for item in items {
        let robot = worker(item)?;
        let result = json_of(&item.result_json, "result_json")?;
        let samples = result
            .get("samples")
            .and_then(serde_json::Value::as_u64)
            .ok_or_else(|| {
                CloudError::Input(format!(
                    "robot {robot}'s TRAIN_GENERATOR item {} has no \"samples\" count in its result",
                    item.id
                ))
            })?;
        let sha = if samples == 0 {
            let found =
                optional_output_of_kind(&state.store, round_id, item, ArtifactKind::EncoderUpdate)
                    .await?;
            let Some(sha) = found else { continue };
            sha
        } else {
            output_of_kind(&state.store, round_id, item, ArtifactKind::EncoderUpdate).await?
        };
        updates.push(Update {
            robot,
            bytes: blob(&state.store, &sha).await?,
            samples,
        });
    }
    if updates.is_empty() {
        return Err(CloudError::Input(format!(
            "round {round_id}: no robot trained the shared encoder in this sub-round (every \
             TRAIN_GENERATOR item completed with 0 samples and no ENCODER_UPDATE)"
        )));
    }
    Ok(updates)
}

/// The updates combined by the round's `encoder_aggregator`, as safetensors
/// bytes.
fn average(config: &RoundConfig, updates: &[Update]) -> CloudResult<Vec<u8>> {
    let specs = Encoder::tensor_specs(&model_config(config)?.generator)?;
    let sets = updates
        .iter()
        .map(|u| {
            let what = format!("robot {}'s ENCODER_UPDATE", u.robot);
            Ok((parameters(&specs, &u.bytes, &what)?, u.samples))
        })
        .collect::<CloudResult<Vec<_>>>()?;
    let averaged = parl_dat::fedavg::aggregate(&sets, config.encoder_aggregator)
        .map_err(|e| CloudError::Input(e.to_string()))?;
    Ok(to_safetensors_bytes(&averaged)?)
}

/// When every item of the latest sub-round s is done: publishes E_{s+1}
/// and queues sub-round s + 1, or after the last one advances to UPLOADS
/// with E_final as every UPLOAD_ARTIFACTS item's input. True when it acted.
pub async fn after_sub_round(
    state: &ServerState,
    view: &RoundView,
    work: &[WorkRow],
) -> CloudResult<bool> {
    let round_id = view.row.id;
    let generator: Vec<&WorkRow> = work
        .iter()
        .filter(|w| w.kind == WorkKind::TrainGenerator)
        .collect();
    let Some(s) = generator.iter().map(|w| w.sub_round).max() else {
        return Ok(false);
    };
    let items: Vec<&WorkRow> = generator.into_iter().filter(|w| w.sub_round == s).collect();
    if items.iter().any(|w| w.state != WorkState::Done) {
        return Ok(false);
    }
    let updates = sub_round_updates(state, round_id, &items).await?;
    let config = view.config.clone();
    let bytes = blocking(state, "encoder_aggregation", move || {
        average(&config, &updates)
    })
    .await?;
    let sha = publish(state, round_id, vec![(ArtifactKind::SharedEncoder, bytes)])
        .await?
        .into_iter()
        .next()
        .ok_or_else(|| CloudError::Task("no averaged encoder stored".into()))?;
    let next = s as u32 + 1;
    tracing::info!(round = round_id, sub_round = s, sha256 = %sha, "FedAvg of encoder updates published");
    if next < view.config.generator_sub_rounds {
        let items = sub_round_work(&view.config, &view.participants, &sha, next);
        state
            .store
            .queue_sub_round(
                round_id,
                Stage::GeneratorTraining,
                WorkKind::TrainGenerator,
                next,
                &items,
            )
            .await?;
        state.work_changed.notify_waiters();
    } else {
        let work = stage_work(Stage::Uploads, &view.config, &view.participants, Some(&sha));
        advance_round_with_work(
            state,
            round_id,
            Stage::GeneratorTraining,
            Stage::Uploads,
            &format!(
                "{} generator sub-rounds averaged",
                view.config.generator_sub_rounds
            ),
            &work,
        )
        .await?;
    }
    Ok(true)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn the_initial_encoder_is_seeded_by_the_round() {
        let config = RoundConfig {
            image_height: 16,
            image_width: 32,
            ..RoundConfig::default()
        };
        let a = initial_encoder_bytes(&config, 1).expect("encoder");
        assert_eq!(a, initial_encoder_bytes(&config, 1).expect("encoder"));
        assert_ne!(a, initial_encoder_bytes(&config, 2).expect("encoder"));
        let specs =
            Encoder::tensor_specs(&model_config(&config).expect("model").generator).expect("specs");
        parameters(&specs, &a, "initial encoder").expect("valid encoder");
    }
}
