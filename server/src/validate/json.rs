//! JSON kinds (metrics, dataset statistics, label sets). Their size caps are
//! small (MiB), so the document is buffered and parsed at the end.

use parl_dat::class_colours::StyleFilter;
use serde_json::Value;

use super::ValidationError;

/// The key of a DATASET_STATS document that holds the robot's quality
/// filter (its class colours and calibrated threshold).
pub const STYLE_FILTER_KEY: &str = "style_filter";

/// What a JSON document must be beyond an object.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum JsonCheck {
    /// Any object.
    Object,
    /// Every leaf a number, string or boolean.
    Metrics,
    /// Dataset statistics: a `style_filter`, if present, is a valid filter.
    DatasetStats,
}

/// The quality filter a DATASET_STATS document carries, checked; `None`
/// when it carries none (the cloud then filters by the discriminator).
pub fn style_filter_of(stats: &Value) -> Result<Option<StyleFilter>, ValidationError> {
    let Some(value) = stats.get(STYLE_FILTER_KEY) else {
        return Ok(None);
    };
    let filter: StyleFilter = serde_json::from_value(value.clone())
        .map_err(|e| ValidationError::Json(format!("{STYLE_FILTER_KEY}: {e}")))?;
    filter
        .check()
        .map_err(|e| ValidationError::Json(format!("{STYLE_FILTER_KEY}: {e}")))?;
    Ok(Some(filter))
}

/// Buffers a JSON document and checks it at the end.
#[derive(Debug)]
pub struct JsonValidator {
    bytes: Vec<u8>,
    check: JsonCheck,
}

impl JsonValidator {
    pub fn new(check: JsonCheck) -> Self {
        Self {
            bytes: Vec::new(),
            check,
        }
    }

    /// Buffers the next bytes.
    pub fn feed(&mut self, bytes: &[u8]) {
        self.bytes.extend_from_slice(bytes);
    }

    /// Parses and checks the document.
    pub fn finish(self) -> Result<(), ValidationError> {
        let value: Value = serde_json::from_slice(&self.bytes)
            .map_err(|e| ValidationError::Json(e.to_string()))?;
        if !value.is_object() {
            return Err(ValidationError::Json("top level must be an object".into()));
        }
        match self.check {
            JsonCheck::Object => {}
            JsonCheck::Metrics => check_metric_leaves(&value, "$")?,
            JsonCheck::DatasetStats => {
                style_filter_of(&value)?;
            }
        }
        Ok(())
    }
}

fn check_metric_leaves(value: &Value, path: &str) -> Result<(), ValidationError> {
    match value {
        Value::Object(map) => map
            .iter()
            .try_for_each(|(key, value)| check_metric_leaves(value, &format!("{path}.{key}"))),
        Value::Array(items) => items
            .iter()
            .enumerate()
            .try_for_each(|(i, value)| check_metric_leaves(value, &format!("{path}[{i}]"))),
        Value::Number(_) | Value::String(_) | Value::Bool(_) => Ok(()),
        Value::Null => Err(ValidationError::Json(format!(
            "{path}: null is not a metric"
        ))),
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn check(text: &str, metrics: bool) -> Result<(), ValidationError> {
        let mut v = JsonValidator::new(if metrics {
            JsonCheck::Metrics
        } else {
            JsonCheck::Object
        });
        v.feed(text.as_bytes());
        v.finish()
    }

    #[test]
    fn metrics_need_an_object_of_values() {
        assert!(check(r#"{"mae": 0.1, "per_task": {"turn": 0.2}}"#, true).is_ok());
        assert!(check(r#"{"mae": null}"#, true).is_err());
        assert!(check(r#"[1, 2]"#, true).is_err());
        assert!(check(r#"{"mae": 0.1"#, true).is_err());
        assert!(check(r#"{"x": null}"#, false).is_ok());
    }

    #[test]
    fn dataset_stats_carry_a_valid_style_filter_or_none() {
        let stats = |filter: &str| {
            let mut v = JsonValidator::new(JsonCheck::DatasetStats);
            v.feed(format!(r#"{{"train_frames": 9{filter}}}"#).as_bytes());
            v.finish()
        };
        let colour = |cov: &str| {
            format!(
                r#", "style_filter": {{"colours": {{"classes": [{{"class": 0, "pixels": 99,
                "mean": [0.1, 0.2, 0.3], "covariance": {cov}}}]}}, "threshold": 0.4,
                "quantile": 0.15, "calibration_paintings": 20}}"#
            )
        };
        assert!(stats("").is_ok());
        assert!(stats(&colour("[0.01, 0, 0, 0, 0.01, 0, 0, 0, 0.01]")).is_ok());
        let singular = stats(&colour("[0, 0, 0, 0, 0, 0, 0, 0, 0]"))
            .expect_err("a singular covariance cannot judge");
        assert!(singular.to_string().contains("style_filter"), "{singular}");
        assert!(stats(&colour("[0.01, 0]")).is_err());
        assert!(stats(r#", "style_filter": 3"#).is_err());
    }
}
