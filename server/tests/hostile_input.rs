//! Property tests of every content decoder a robot can reach through an
//! upload: safetensors, map bundles and image sets (container and PNG
//! members), JSON and metrics. Hostile bytes, fed in arbitrary pieces, must
//! give an error — never a panic — and never make the validator allocate
//! more than the input justifies (a header claiming 2^60 bytes allocates
//! nothing of the sort).
//!
//! 256 cases per property (bounded so CI stays fast); `PROPTEST_CASES`
//! raises it for a longer local run.

use std::alloc::{GlobalAlloc, Layout, System};
use std::cell::Cell;
use std::io::Cursor;

use parl_proto::bundle::{BundleIndex, BundleSplitter, BundleWriter, Layer, VERSION};
use parl_proto::v1::ArtifactKind;
use parl_server::validate::{ClassIds, ContentValidator, ModelSpecs, Rules};
use proptest::prelude::*;

// ------------------------------------------------------------ allocation probe

/// The system allocator, noting the largest single allocation per thread.
struct LargestAllocation;

thread_local! {
    static LARGEST: Cell<usize> = const { Cell::new(0) };
}

fn note(size: usize) {
    let _ = LARGEST.try_with(|largest| {
        if size > largest.get() {
            largest.set(size);
        }
    });
}

// SAFETY: every call forwards to `System` with the caller's arguments; the
// bookkeeping touches only a const-initialised thread-local `Cell`, which
// neither allocates nor unwinds.
unsafe impl GlobalAlloc for LargestAllocation {
    unsafe fn alloc(&self, layout: Layout) -> *mut u8 {
        note(layout.size());
        // SAFETY: forwarded contract.
        unsafe { System.alloc(layout) }
    }

    unsafe fn alloc_zeroed(&self, layout: Layout) -> *mut u8 {
        note(layout.size());
        // SAFETY: forwarded contract.
        unsafe { System.alloc_zeroed(layout) }
    }

    unsafe fn realloc(&self, ptr: *mut u8, layout: Layout, new_size: usize) -> *mut u8 {
        note(new_size);
        // SAFETY: forwarded contract.
        unsafe { System.realloc(ptr, layout, new_size) }
    }

    unsafe fn dealloc(&self, ptr: *mut u8, layout: Layout) {
        // SAFETY: forwarded contract.
        unsafe { System.dealloc(ptr, layout) }
    }
}

#[global_allocator]
static ALLOCATOR: LargestAllocation = LargestAllocation;

/// Runs `f` and returns its result with the largest allocation it made.
fn largest_allocation<T>(f: impl FnOnce() -> T) -> (T, usize) {
    LARGEST.with(|l| l.set(0));
    let out = f();
    (out, LARGEST.with(Cell::get))
}

#[test]
fn the_probe_sees_large_allocations() {
    let (v, largest) = largest_allocation(|| vec![1u8; 3 * MIB]);
    assert_eq!(v.len(), 3 * MIB);
    assert!(largest >= 3 * MIB, "probe saw {largest} bytes");
}

// ------------------------------------------------------------ helpers

const MIB: usize = 1 << 20;

fn config() -> ProptestConfig {
    ProptestConfig {
        cases: std::env::var("PROPTEST_CASES")
            .ok()
            .and_then(|v| v.parse().ok())
            .unwrap_or(256),
        failure_persistence: None,
        ..ProptestConfig::default()
    }
}

/// Feeds `bytes` in `pieces` to a validator of `kind` declared `total_size`
/// long; `Ok` only if every piece and the end were accepted.
fn validate(
    kind: ArtifactKind,
    total_size: u64,
    bytes: &[u8],
    pieces: &[usize],
) -> Result<(), String> {
    let specs = ModelSpecs::default();
    let class_ids = ClassIds::default();
    let rules = Rules {
        specs: &specs,
        class_ids: &class_ids,
        max_bundle_frames: 1 << 20,
    };
    let mut validator = ContentValidator::new(kind, total_size, rules).ok_or("no validator")?;
    let mut rest = bytes;
    let mut sizes = pieces.iter().cycle();
    while !rest.is_empty() {
        let n = (*sizes.next().unwrap_or(&1)).clamp(1, rest.len());
        validator.feed(&rest[..n]).map_err(|e| e.to_string())?;
        rest = &rest[n..];
    }
    validator.finish().map_err(|e| e.to_string())
}

/// Extreme and ordinary u64 values.
fn wild_u64() -> impl Strategy<Value = u64> {
    prop_oneof![
        Just(0u64),
        Just(1),
        Just(8),
        Just(1 << 32),
        Just(1 << 60),
        Just(i64::MAX as u64),
        Just(u64::MAX - 7),
        Just(u64::MAX),
        0u64..4096,
        any::<u64>(),
    ]
}

fn wild_u32() -> impl Strategy<Value = u32> {
    prop_oneof![
        Just(0u32),
        Just(1),
        Just(4096),
        Just(4097),
        Just(65_535),
        Just(u32::MAX),
        0u32..64,
        any::<u32>(),
    ]
}

fn pieces() -> impl Strategy<Value = Vec<usize>> {
    prop::collection::vec(1usize..300, 1..6)
}

const ALL_KINDS: [ArtifactKind; 13] = [
    ArtifactKind::SharedEncoder,
    ArtifactKind::EncoderUpdate,
    ArtifactKind::StyleHead,
    ArtifactKind::Discriminator,
    ArtifactKind::MapBundle,
    ArtifactKind::DatasetStats,
    ArtifactKind::Metrics,
    ArtifactKind::AugmentedMapSet,
    ArtifactKind::GeneratedImageSet,
    ArtifactKind::LabelSet,
    ArtifactKind::AssistedPolicy,
    ArtifactKind::LocalPolicy,
    ArtifactKind::WhereWhat,
];

// ------------------------------------------------------------ safetensors

/// A safetensors file from hostile parts: header length, entries and the
/// number of data bytes are all chosen independently.
fn safetensors_parts() -> impl Strategy<Value = (u64, Vec<u8>, usize)> {
    let dtype = prop_oneof![
        Just("F32".to_owned()),
        Just("U8".to_owned()),
        Just("F64".to_owned()),
        Just("".to_owned()),
        "[A-Z0-9_]{1,8}",
    ];
    let shape = prop::collection::vec(wild_u64(), 0..5);
    let entry = ("[a-z.]{0,12}", dtype, shape, wild_u64(), wild_u64());
    (
        prop::collection::vec(entry, 0..5),
        prop_oneof![Just(None), Just(Some(u64::MAX)), Just(Some(1u64 << 60)), any::<u64>().prop_map(Some)],
        0usize..512,
    )
        .prop_map(|(entries, header_len, data)| {
            let mut header = serde_json::Map::new();
            for (name, dtype, shape, begin, end) in entries {
                header.insert(
                    name,
                    serde_json::json!({"dtype": dtype, "shape": shape, "data_offsets": [begin, end]}),
                );
            }
            let json = serde_json::to_vec(&header).unwrap_or_default();
            (header_len.unwrap_or(json.len() as u64), json, data)
        })
}

proptest! {
    #![proptest_config(config())]

    #[test]
    fn safetensors_with_hostile_headers_is_refused_without_big_allocations(
        (header_len, json, data) in safetensors_parts(),
        declared in prop_oneof![Just(None), wild_u64().prop_map(Some)],
        pieces in pieces(),
    ) {
        let mut bytes = header_len.to_le_bytes().to_vec();
        bytes.extend_from_slice(&json);
        bytes.resize(bytes.len() + data, 0);
        let total = declared.unwrap_or(bytes.len() as u64);
        let (result, largest) =
            largest_allocation(|| validate(ArtifactKind::EncoderUpdate, total, &bytes, &pieces));
        if total != bytes.len() as u64 || header_len != json.len() as u64 {
            prop_assert!(result.is_err(), "accepted a lying file: {result:?}");
        }
        prop_assert!(largest < MIB, "largest allocation {largest} bytes");
    }

    #[test]
    fn every_kind_refuses_arbitrary_bytes_without_panicking(
        kind in prop::sample::select(ALL_KINDS.to_vec()),
        bytes in prop::collection::vec(any::<u8>(), 0..2048),
        declared in prop_oneof![Just(None), wild_u64().prop_map(Some)],
        pieces in pieces(),
    ) {
        let total = declared.unwrap_or(bytes.len() as u64);
        let (_result, largest) = largest_allocation(|| validate(kind, total, &bytes, &pieces));
        // Bundle parsing may reserve up to one 1 MiB piece for a lying
        // length prefix; nothing else comes close.
        prop_assert!(largest <= MIB + 64 * 1024, "{kind:?}: largest allocation {largest} bytes");
    }
}

// ------------------------------------------------------------ bundles

fn png(image: image::DynamicImage) -> Vec<u8> {
    let mut out = Cursor::new(Vec::new());
    image
        .write_to(&mut out, image::ImageFormat::Png)
        .unwrap_or_default();
    out.into_inner()
}

/// A valid 2-frame, 4×8 map bundle.
fn valid_map_bundle() -> Vec<u8> {
    let (h, w) = (4u32, 8u32);
    let index = BundleIndex {
        version: VERSION,
        layers: vec![Layer::Semantic, Layer::Instance],
        height: h,
        width: w,
        frames: vec!["a".into(), "b".into()],
        source: Vec::new(),
        tasks: Vec::new(),
    };
    let semantic = png(image::DynamicImage::ImageLuma8(
        image::ImageBuffer::from_fn(w, h, |x, _| image::Luma([if x < 4 { 0u8 } else { 13 }])),
    ));
    let instance = png(image::DynamicImage::ImageLuma16(
        image::ImageBuffer::from_fn(w, h, |x, _| {
            image::Luma([if x < 4 { 0u16 } else { 13_001 }])
        }),
    ));
    let Ok(mut writer) = BundleWriter::new(Vec::new(), index) else {
        return Vec::new();
    };
    for _ in 0..2 {
        if writer.push_frame(&[&semantic, &instance]).is_err() {
            return Vec::new();
        }
    }
    writer.finish().unwrap_or_default()
}

/// One mutation of a byte string.
#[derive(Debug, Clone)]
enum Mutation {
    Flip(usize, u8),
    Truncate(usize),
    Insert(usize, Vec<u8>),
    /// Overwrites 4 bytes (a length prefix, a PNG dimension...) with `u32`.
    Word(usize, u32),
}

fn mutation() -> impl Strategy<Value = Mutation> {
    prop_oneof![
        (any::<usize>(), 1u8..=255).prop_map(|(at, x)| Mutation::Flip(at, x)),
        any::<usize>().prop_map(Mutation::Truncate),
        (any::<usize>(), prop::collection::vec(any::<u8>(), 1..16))
            .prop_map(|(at, b)| Mutation::Insert(at, b)),
        (any::<usize>(), wild_u32()).prop_map(|(at, w)| Mutation::Word(at, w)),
    ]
}

fn mutate(mut bytes: Vec<u8>, mutations: &[Mutation]) -> Vec<u8> {
    for m in mutations {
        let len = bytes.len().max(1);
        match m {
            Mutation::Flip(at, x) => {
                if let Some(b) = bytes.get_mut(at % len) {
                    *b ^= x;
                }
            }
            Mutation::Truncate(at) => bytes.truncate(at % len),
            Mutation::Insert(at, extra) => {
                let at = (at % len).min(bytes.len());
                bytes.splice(at..at, extra.iter().copied());
            }
            Mutation::Word(at, word) => {
                let at = at % len;
                if at + 4 <= bytes.len() {
                    bytes[at..at + 4].copy_from_slice(&word.to_le_bytes());
                }
            }
        }
    }
    bytes
}

/// A PNG that is only a signature and an IHDR chunk (valid CRC) claiming
/// `width`×`height` of a colour type and bit depth, then a truncated IDAT.
fn png_header_only(width: u32, height: u32, color: u8, depth: u8) -> Vec<u8> {
    let mut ihdr = Vec::new();
    ihdr.extend_from_slice(&width.to_be_bytes());
    ihdr.extend_from_slice(&height.to_be_bytes());
    ihdr.extend_from_slice(&[depth, color, 0, 0, 0]);
    let mut out = b"\x89PNG\r\n\x1a\n".to_vec();
    for (kind, data) in [(&b"IHDR"[..], ihdr), (&b"IDAT"[..], vec![0x78, 0x9c, 0x01])] {
        out.extend_from_slice(&(data.len() as u32).to_be_bytes());
        let mut crc_input = kind.to_vec();
        crc_input.extend_from_slice(&data);
        out.extend_from_slice(kind);
        out.extend_from_slice(&data);
        out.extend_from_slice(&crc32(&crc_input).to_be_bytes());
    }
    out
}

fn crc32(bytes: &[u8]) -> u32 {
    let mut crc = 0xffff_ffffu32;
    for &b in bytes {
        crc ^= u32::from(b);
        for _ in 0..8 {
            crc = if crc & 1 == 1 {
                (crc >> 1) ^ 0xedb8_8320
            } else {
                crc >> 1
            };
        }
    }
    !crc
}

/// A bundle whose index and single member claim the given sizes.
fn lying_bundle(layers: Vec<Layer>, height: u32, width: u32, member: &[u8]) -> Vec<u8> {
    let index = serde_json::json!({
        "version": VERSION, "layers": layers, "height": height, "width": width, "frames": ["f"],
    });
    let json = serde_json::to_vec(&index).unwrap_or_default();
    let mut out = b"PARLBNDL".to_vec();
    out.extend_from_slice(&(json.len() as u32).to_le_bytes());
    out.extend_from_slice(&json);
    out.extend_from_slice(&(member.len() as u32).to_le_bytes());
    out.extend_from_slice(member);
    out
}

proptest! {
    #![proptest_config(config())]

    #[test]
    fn mutated_map_bundles_are_handled_without_panics(
        mutations in prop::collection::vec(mutation(), 1..4),
        pieces in pieces(),
        images in any::<bool>(),
    ) {
        let bytes = mutate(valid_map_bundle(), &mutations);
        let kind = if images { ArtifactKind::GeneratedImageSet } else { ArtifactKind::MapBundle };
        let (_result, largest) =
            largest_allocation(|| validate(kind, bytes.len() as u64, &bytes, &pieces));
        prop_assert!(largest <= 2 * MIB, "largest allocation {largest} bytes");
    }

    #[test]
    fn bundle_splitter_takes_any_bytes_in_any_pieces(
        prefix in prop_oneof![Just(b"PARLBNDL".to_vec()), Just(Vec::new())],
        index_len in wild_u32(),
        rest in prop::collection::vec(any::<u8>(), 0..1024),
        pieces in pieces(),
    ) {
        let mut bytes = prefix;
        bytes.extend_from_slice(&index_len.to_le_bytes());
        bytes.extend_from_slice(&rest);
        let ((), largest) = largest_allocation(|| {
            let mut splitter = BundleSplitter::new();
            let mut at = 0;
            let mut sizes = pieces.iter().cycle();
            while at < bytes.len() {
                let n = (*sizes.next().unwrap_or(&1)).min(bytes.len() - at);
                if splitter.feed(&bytes[at..at + n]).is_err() {
                    return;
                }
                at += n;
            }
            let _ = splitter.finish();
        });
        prop_assert!(largest <= MIB + 64 * 1024, "largest allocation {largest} bytes");
    }

    #[test]
    fn pngs_claiming_huge_frames_are_refused_before_their_pixels_are_allocated(
        index_h in wild_u32(),
        index_w in wild_u32(),
        png_h in wild_u32(),
        png_w in wild_u32(),
        (color, depth) in prop::sample::select(vec![(0u8, 8u8), (0, 16), (2, 8), (2, 16), (6, 16), (3, 8), (4, 8)]),
        layer in prop::sample::select(vec![Layer::Semantic, Layer::Image]),
    ) {
        let member = png_header_only(png_w, png_h, color, depth);
        let (kind, layers) = match layer {
            Layer::Image => (ArtifactKind::GeneratedImageSet, vec![Layer::Image]),
            _ => (ArtifactKind::MapBundle, vec![Layer::Semantic, Layer::Instance]),
        };
        let bytes = lying_bundle(layers, index_h, index_w, &member);
        let (result, largest) =
            largest_allocation(|| validate(kind, bytes.len() as u64, &bytes, &[bytes.len()]));
        prop_assert!(result.is_err(), "a header-only PNG was accepted");
        // Never more than the largest legal frame at 3 bytes per pixel.
        let legal = parl_server::validate::MAX_FRAME_PIXELS as usize * 3 + 2 * MIB;
        prop_assert!(largest <= legal, "largest allocation {largest} bytes");
        if u64::from(index_h) * u64::from(index_w) > parl_server::validate::MAX_FRAME_PIXELS {
            prop_assert!(largest <= 2 * MIB, "an oversized index allocated {largest} bytes");
        }
    }
}

// ------------------------------------------------------------ JSON

fn json_value() -> impl Strategy<Value = serde_json::Value> {
    let leaf = prop_oneof![
        Just(serde_json::Value::Null),
        any::<bool>().prop_map(serde_json::Value::Bool),
        any::<f64>().prop_map(|f| serde_json::Number::from_f64(f)
            .map_or(serde_json::Value::Null, serde_json::Value::Number)),
        any::<i64>().prop_map(|i| serde_json::Value::Number(i.into())),
        ".{0,16}".prop_map(serde_json::Value::String),
    ];
    leaf.prop_recursive(6, 64, 8, |inner| {
        prop_oneof![
            prop::collection::vec(inner.clone(), 0..8).prop_map(serde_json::Value::Array),
            prop::collection::btree_map(".{0,8}", inner, 0..8)
                .prop_map(|m| serde_json::Value::Object(m.into_iter().collect())),
        ]
    })
}

proptest! {
    #![proptest_config(config())]

    #[test]
    fn metrics_accept_exactly_objects_of_values(value in json_value(), pieces in pieces()) {
        let bytes = serde_json::to_vec(&value).unwrap_or_default();
        let result = validate(ArtifactKind::Metrics, bytes.len() as u64, &bytes, &pieces);
        fn leaves_ok(v: &serde_json::Value) -> bool {
            match v {
                serde_json::Value::Null => false,
                serde_json::Value::Array(a) => a.iter().all(leaves_ok),
                serde_json::Value::Object(o) => o.values().all(leaves_ok),
                _ => true,
            }
        }
        let expected = value.is_object() && leaves_ok(&value);
        prop_assert_eq!(result.is_ok(), expected, "{:?}", result);
    }

    #[test]
    fn deeply_nested_json_is_refused_without_overflowing_the_stack(
        // serde_json stops at 128 levels; deeper must be refused, not recursed.
        depth in 200usize..200_000,
        (open, close) in prop::sample::select(vec![("[", "]"), ("{\"a\":", "}")]),
    ) {
        // Well-formed but deeper than any parser stack should follow.
        let mut text = String::from("{\"x\":");
        text.push_str(&open.repeat(depth));
        text.push('1');
        text.push_str(&close.repeat(depth));
        text.push('}');
        let bytes = text.into_bytes();
        for kind in [ArtifactKind::Metrics, ArtifactKind::DatasetStats, ArtifactKind::LabelSet] {
            prop_assert!(validate(kind, bytes.len() as u64, &bytes, &[4096]).is_err());
        }
    }
}
