//! Streaming safetensors check: the 8-byte header length and the JSON header
//! are parsed from the first bytes; the tensor data that follows is only
//! counted, never buffered.
//!
//! Format (huggingface/safetensors): `u64` LE header length N, N bytes of JSON
//! `{name: {dtype, shape, data_offsets: [begin, end]}, "__metadata__": {..}}`,
//! then the data, offsets relative to its start.

use std::collections::BTreeMap;

use serde::Deserialize;
use serde_json::Value;

use super::ValidationError;

/// Largest JSON header accepted, bytes.
const MAX_HEADER_BYTES: u64 = 16 << 20;

/// Required shape of one tensor.
pub type TensorSpec = Vec<u64>;

#[derive(Debug, Deserialize)]
struct TensorEntry {
    dtype: String,
    shape: Vec<u64>,
    data_offsets: [u64; 2],
}

/// Validates a safetensors file fed in pieces.
#[derive(Debug)]
pub struct SafetensorsValidator {
    total_size: u64,
    required: BTreeMap<String, TensorSpec>,
    head: Vec<u8>,
    header_len: Option<u64>,
    header_done: bool,
    seen: u64,
}

impl SafetensorsValidator {
    /// A validator for a file of `total_size` bytes holding `required`.
    pub fn new(total_size: u64, required: BTreeMap<String, TensorSpec>) -> Self {
        Self {
            total_size,
            required,
            head: Vec::new(),
            header_len: None,
            header_done: false,
            seen: 0,
        }
    }

    /// Checks the next bytes.
    pub fn feed(&mut self, bytes: &[u8]) -> Result<(), ValidationError> {
        self.seen += bytes.len() as u64;
        if self.header_done {
            return Ok(());
        }
        let wanted = match self.header_len {
            None => 8,
            Some(len) => 8 + len,
        };
        let room = (wanted as usize)
            .saturating_sub(self.head.len())
            .min(bytes.len());
        self.head.extend_from_slice(&bytes[..room]);
        let rest = &bytes[room..];
        if self.header_len.is_none() && self.head.len() == 8 {
            let mut le = [0u8; 8];
            le.copy_from_slice(&self.head);
            let len = u64::from_le_bytes(le);
            if len == 0 || len > MAX_HEADER_BYTES {
                return Err(bad(format!(
                    "header length {len} (must be 1..={MAX_HEADER_BYTES})"
                )));
            }
            if 8 + len > self.total_size {
                return Err(bad(format!(
                    "header length {len} exceeds the file size {}",
                    self.total_size
                )));
            }
            self.header_len = Some(len);
            self.seen -= rest.len() as u64;
            return self.feed(rest);
        }
        if let Some(len) = self.header_len
            && self.head.len() as u64 == 8 + len
        {
            self.check_header(&self.head[8..], self.total_size - 8 - len)?;
            self.header_done = true;
            self.head = Vec::new();
        }
        Ok(())
    }

    /// Checks the whole file was seen.
    pub fn finish(self) -> Result<(), ValidationError> {
        if !self.header_done {
            return Err(bad("file ends inside the header".into()));
        }
        if self.seen != self.total_size {
            return Err(bad(format!("{} of {} bytes", self.seen, self.total_size)));
        }
        Ok(())
    }

    fn check_header(&self, json: &[u8], data_len: u64) -> Result<(), ValidationError> {
        let header: BTreeMap<String, Value> = serde_json::from_slice(json)
            .map_err(|e| bad(format!("header is not a JSON object: {e}")))?;
        let mut spans = Vec::with_capacity(header.len());
        let mut shapes = BTreeMap::new();
        for (name, value) in header {
            if name == "__metadata__" {
                continue;
            }
            let entry: TensorEntry =
                serde_json::from_value(value).map_err(|e| ValidationError::Tensor {
                    name: name.clone(),
                    problem: e.to_string(),
                })?;
            let elem = dtype_size(&entry.dtype).ok_or_else(|| ValidationError::Tensor {
                name: name.clone(),
                problem: format!("unknown dtype {}", entry.dtype),
            })?;
            let [begin, end] = entry.data_offsets;
            let elems = entry
                .shape
                .iter()
                .try_fold(1u64, |acc, d| acc.checked_mul(*d));
            let bytes = elems.and_then(|n| n.checked_mul(elem));
            if end < begin || Some(end - begin) != bytes {
                return Err(ValidationError::Tensor {
                    name,
                    problem: format!(
                        "offsets {begin}..{end} do not fit shape {:?} of {}",
                        entry.shape, entry.dtype
                    ),
                });
            }
            spans.push((begin, end, name.clone()));
            shapes.insert(name, entry.shape);
        }
        spans.sort();
        let mut at = 0;
        for (begin, end, name) in &spans {
            if *begin != at {
                return Err(ValidationError::Tensor {
                    name: name.clone(),
                    problem: format!("starts at {begin}, expected {at} (gap or overlap)"),
                });
            }
            at = *end;
        }
        if at != data_len {
            return Err(bad(format!(
                "tensors cover {at} bytes but the file holds {data_len} data bytes"
            )));
        }
        for (name, shape) in &self.required {
            match shapes.get(name) {
                None => {
                    return Err(ValidationError::Tensor {
                        name: name.clone(),
                        problem: "missing".into(),
                    });
                }
                Some(got) if got != shape => {
                    return Err(ValidationError::Tensor {
                        name: name.clone(),
                        problem: format!("shape {got:?}, expected {shape:?}"),
                    });
                }
                Some(_) => {}
            }
        }
        Ok(())
    }
}

fn bad(problem: String) -> ValidationError {
    ValidationError::Safetensors(problem)
}

fn dtype_size(dtype: &str) -> Option<u64> {
    Some(match dtype {
        "BOOL" | "U8" | "I8" | "F8_E5M2" | "F8_E4M3" => 1,
        "I16" | "U16" | "F16" | "BF16" => 2,
        "I32" | "U32" | "F32" => 4,
        "I64" | "U64" | "F64" => 8,
        _ => return None,
    })
}

#[cfg(test)]
mod tests {
    use super::*;

    /// A valid file of F32 zeros with these tensors.
    fn file(tensors: &[(&str, &[u64])]) -> Vec<u8> {
        parl_test_support::safetensors(tensors)
    }

    fn check(
        bytes: &[u8],
        required: &[(&str, &[u64])],
        piece: usize,
    ) -> Result<(), ValidationError> {
        let required = required
            .iter()
            .map(|(n, s)| ((*n).to_owned(), s.to_vec()))
            .collect();
        let mut v = SafetensorsValidator::new(bytes.len() as u64, required);
        for chunk in bytes.chunks(piece) {
            v.feed(chunk)?;
        }
        v.finish()
    }

    #[test]
    fn accepts_required_tensors_in_any_piece_size() {
        let bytes = file(&[("a", &[2, 3]), ("b", &[4])]);
        for piece in [1, 7, 8, 9, 1000] {
            check(&bytes, &[("a", &[2, 3])], piece).expect("valid");
        }
    }

    #[test]
    fn rejects_missing_or_misshapen_tensors_and_garbage() {
        let bytes = file(&[("a", &[2, 3])]);
        assert!(matches!(
            check(&bytes, &[("b", &[1])], 64),
            Err(ValidationError::Tensor { .. })
        ));
        assert!(matches!(
            check(&bytes, &[("a", &[3, 2])], 64),
            Err(ValidationError::Tensor { .. })
        ));
        assert!(check(b"definitely not safetensors", &[], 64).is_err());
        let mut short = bytes.clone();
        short.truncate(bytes.len() - 4);
        assert!(check(&short, &[], 64).is_err());
    }
}
