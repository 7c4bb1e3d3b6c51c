//! JSON kinds (metrics, dataset statistics, label sets). Their size caps are
//! small (MiB), so the document is buffered and parsed at the end.

use serde_json::Value;

use super::ValidationError;

/// Buffers a JSON document and checks it at the end.
#[derive(Debug)]
pub struct JsonValidator {
    bytes: Vec<u8>,
    metrics: bool,
}

impl JsonValidator {
    /// `metrics`: also require every leaf to be a number, string or boolean.
    pub fn new(metrics: bool) -> Self {
        Self {
            bytes: Vec::new(),
            metrics,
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
        if self.metrics {
            check_metric_leaves(&value, "$")?;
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
        let mut v = JsonValidator::new(metrics);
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
}
