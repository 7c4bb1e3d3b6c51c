//! Streaming safetensors check: the 8-byte header length and the JSON header
//! are parsed from the first bytes; the tensor data that follows is never
//! buffered, only counted and, for float tensors, scanned for NaN and ±∞ (a
//! non-finite weight from one robot would otherwise reach FedAvg, the
//! labeller or a peer's fine-tuning).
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
    scan: FiniteScan,
}

/// A float encoding whose non-finite values are refused.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
enum Float {
    F16,
    Bf16,
    F32,
    F64,
}

impl Float {
    fn of(dtype: &str) -> Option<Self> {
        Some(match dtype {
            "F16" => Self::F16,
            "BF16" => Self::Bf16,
            "F32" => Self::F32,
            "F64" => Self::F64,
            _ => return None,
        })
    }

    fn width(self) -> usize {
        match self {
            Self::F16 | Self::Bf16 => 2,
            Self::F32 => 4,
            Self::F64 => 8,
        }
    }

    /// Whether one little-endian element is NaN or ±∞: its exponent bits are
    /// all ones.
    fn non_finite(self, element: &[u8]) -> bool {
        let all_ones = |bits: u64, exponent: u64| bits & exponent == exponent;
        match (self, element) {
            (Self::F16, &[a, b]) => all_ones(u16::from_le_bytes([a, b]).into(), 0x7C00),
            (Self::Bf16, &[a, b]) => all_ones(u16::from_le_bytes([a, b]).into(), 0x7F80),
            (Self::F32, &[a, b, c, d]) => {
                all_ones(u32::from_le_bytes([a, b, c, d]).into(), 0x7F80_0000)
            }
            (Self::F64, e) => e
                .try_into()
                .is_ok_and(|e| all_ones(u64::from_le_bytes(e), 0x7FF0_0000_0000_0000)),
            // Callers pass whole elements (`chunks_exact`, the carry).
            _ => false,
        }
    }
}

/// One tensor's bytes in the data section.
#[derive(Debug)]
struct Span {
    begin: u64,
    end: u64,
    name: String,
    float: Option<Float>,
}

/// The data section scanned as it streams past (spans sorted and contiguous,
/// as `check_header` made sure).
#[derive(Debug, Default)]
struct FiniteScan {
    spans: Vec<Span>,
    /// Data bytes seen.
    at: u64,
    /// The span `at` is in.
    span: usize,
    /// The bytes of an element split between two pieces.
    carry: Vec<u8>,
}

impl FiniteScan {
    fn feed(&mut self, mut data: &[u8]) -> Result<(), ValidationError> {
        while !data.is_empty() {
            while self.spans.get(self.span).is_some_and(|s| self.at >= s.end) {
                self.span += 1;
                self.carry.clear();
            }
            let Some(span) = self.spans.get(self.span) else {
                return Ok(());
            };
            let take = (span.end - self.at).min(data.len() as u64) as usize;
            let (piece, rest) = data.split_at(take);
            if let Some(float) = span.float {
                let first = (self.at - span.begin) / float.width() as u64;
                if let Some(k) = non_finite_at(float, &mut self.carry, piece) {
                    return Err(ValidationError::Tensor {
                        name: span.name.clone(),
                        problem: format!("element {} is NaN or infinite", first + k as u64),
                    });
                }
            }
            self.at += take as u64;
            data = rest;
        }
        Ok(())
    }
}

/// The index (from the first element `carry` starts or `piece` starts) of
/// the first non-finite element of `carry ++ piece`; what is left of a split
/// element goes back into `carry`.
fn non_finite_at(float: Float, carry: &mut Vec<u8>, mut piece: &[u8]) -> Option<usize> {
    let width = float.width();
    let mut index = 0;
    if !carry.is_empty() {
        let need = (width - carry.len()).min(piece.len());
        carry.extend_from_slice(&piece[..need]);
        piece = &piece[need..];
        if carry.len() < width {
            return None;
        }
        if float.non_finite(carry) {
            return Some(0);
        }
        carry.clear();
        index = 1;
    }
    let elements = piece.chunks_exact(width);
    carry.extend_from_slice(elements.remainder());
    elements
        .enumerate()
        .find(|(_, e)| float.non_finite(e))
        .map(|(k, _)| index + k)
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
            scan: FiniteScan::default(),
        }
    }

    /// Checks the next bytes.
    pub fn feed(&mut self, bytes: &[u8]) -> Result<(), ValidationError> {
        self.seen += bytes.len() as u64;
        if self.header_done {
            return self.scan.feed(bytes);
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
            self.scan.spans = self.check_header(&self.head[8..], self.total_size - 8 - len)?;
            self.header_done = true;
            self.head = Vec::new();
            return self.scan.feed(rest);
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

    /// Checks the header; returns the tensors' spans in data order.
    fn check_header(&self, json: &[u8], data_len: u64) -> Result<Vec<Span>, ValidationError> {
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
            spans.push(Span {
                begin,
                end,
                name: name.clone(),
                float: Float::of(&entry.dtype),
            });
            shapes.insert(name, entry.shape);
        }
        spans.sort_by_key(|s| (s.begin, s.end));
        let mut at = 0;
        for span in &spans {
            if span.begin != at {
                return Err(ValidationError::Tensor {
                    name: span.name.clone(),
                    problem: format!("starts at {}, expected {at} (gap or overlap)", span.begin),
                });
            }
            at = span.end;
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
        Ok(spans)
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

    #[test]
    fn nan_and_infinities_are_refused_in_any_piece_size_and_naming_the_element() {
        let bytes = file(&[("a", &[2, 3]), ("b", &[4])]);
        let data_start = bytes.len() - 10 * 4;
        // b[2] (element 2 of the second tensor, which starts at byte 24).
        let at = data_start + 24 + 2 * 4;
        for bad in [f32::NAN, f32::INFINITY, f32::NEG_INFINITY] {
            let mut poisoned = bytes.clone();
            poisoned[at..at + 4].copy_from_slice(&bad.to_le_bytes());
            for piece in [1, 3, 5, 8, 1000] {
                let r = check(&poisoned, &[], piece);
                assert!(
                    matches!(&r, Err(ValidationError::Tensor { name, problem })
                        if name == "b" && problem.contains("element 2")),
                    "{bad} in pieces of {piece}: {r:?}"
                );
            }
        }
        // Large finite values, subnormals and -0 are fine.
        let mut odd = bytes.clone();
        for (k, v) in [f32::MAX, f32::MIN_POSITIVE / 2.0, -0.0].iter().enumerate() {
            let at = data_start + 4 * k;
            odd[at..at + 4].copy_from_slice(&v.to_le_bytes());
        }
        check(&odd, &[], 7).expect("finite values pass");
    }

    #[test]
    fn each_float_width_knows_its_non_finite_values() {
        assert!(Float::F64.non_finite(&f64::NAN.to_le_bytes()));
        assert!(Float::F64.non_finite(&f64::NEG_INFINITY.to_le_bytes()));
        assert!(!Float::F64.non_finite(&f64::MAX.to_le_bytes()));
        // F16: 0x7C00 = +inf, 0x7E00 = NaN, 0x7BFF = max; BF16: 0x7F80 = +inf.
        assert!(Float::F16.non_finite(&0x7C00u16.to_le_bytes()));
        assert!(Float::F16.non_finite(&0xFE00u16.to_le_bytes()));
        assert!(!Float::F16.non_finite(&0x7BFFu16.to_le_bytes()));
        assert!(Float::Bf16.non_finite(&0x7F80u16.to_le_bytes()));
        assert!(!Float::Bf16.non_finite(&0x7F7Fu16.to_le_bytes()));
        assert_eq!(Float::of("I32"), None);
    }
}
