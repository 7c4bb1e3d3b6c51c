//! Hostile messages against a real server on loopback, as property tests:
//! upload headers with extreme values (huge sizes, offsets past the end,
//! unknown kinds, empty and odd names), and raw bytes sent as the protobuf
//! body of every RPC. Each case must get a clear status — never a panic, a
//! dropped connection or an INTERNAL from our own code — nothing may become
//! visible, and no claimed size may turn into an allocation.
//!
//! 256 cases per property (`PROPTEST_CASES` raises it).

mod common;

use std::alloc::{GlobalAlloc, Layout, System};
use std::cell::Cell;
use std::sync::atomic::{AtomicUsize, Ordering};

use common::*;
use parl_proto::v1::{self as pb, UploadHeader, UploadRequest, upload_request};
use proptest::prelude::*;
use proptest::test_runner::{TestCaseError, TestRunner};
use tonic::Code;
use tonic::codec::{Codec, DecodeBuf, Decoder, EncodeBuf, Encoder};

// ------------------------------------------------------------ allocation probe

/// The system allocator, noting the largest single allocation in the
/// process (server and client share it here).
struct LargestAllocation;

static LARGEST: AtomicUsize = AtomicUsize::new(0);

// SAFETY: every call forwards to `System` with the caller's arguments; the
// bookkeeping is one relaxed atomic, which neither allocates nor unwinds.
unsafe impl GlobalAlloc for LargestAllocation {
    unsafe fn alloc(&self, layout: Layout) -> *mut u8 {
        LARGEST.fetch_max(layout.size(), Ordering::Relaxed);
        // SAFETY: forwarded contract.
        unsafe { System.alloc(layout) }
    }

    unsafe fn alloc_zeroed(&self, layout: Layout) -> *mut u8 {
        LARGEST.fetch_max(layout.size(), Ordering::Relaxed);
        // SAFETY: forwarded contract.
        unsafe { System.alloc_zeroed(layout) }
    }

    unsafe fn realloc(&self, ptr: *mut u8, layout: Layout, new_size: usize) -> *mut u8 {
        LARGEST.fetch_max(new_size, Ordering::Relaxed);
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

/// Largest single allocation allowed while hostile messages are served: a
/// few message buffers, far below any size a header claims.
const ALLOCATION_BOUND: usize = 16 << 20;

fn cases() -> u32 {
    std::env::var("PROPTEST_CASES")
        .ok()
        .and_then(|v| v.parse().ok())
        .unwrap_or(256)
}

fn runner() -> TestRunner {
    TestRunner::new(ProptestConfig {
        cases: cases(),
        failure_persistence: None,
        ..ProptestConfig::default()
    })
}

/// Codes a hostile request may get: each says what was wrong with it.
const CLEAR_CODES: [Code; 7] = [
    Code::InvalidArgument,
    Code::NotFound,
    Code::ResourceExhausted,
    Code::FailedPrecondition,
    Code::PermissionDenied,
    Code::Unauthenticated,
    Code::Aborted,
];

// ------------------------------------------------------------ upload headers

fn wild_u64() -> impl Strategy<Value = u64> {
    prop_oneof![
        Just(0u64),
        Just(1),
        Just(16 << 20),
        Just((16 << 20) + 1),
        Just(1 << 60),
        Just(i64::MAX as u64),
        Just(i64::MAX as u64 + 1),
        Just(u64::MAX),
        0u64..100,
        any::<u64>(),
    ]
}

fn sha_like() -> impl Strategy<Value = String> {
    prop_oneof![
        Just(String::new()),
        Just("0".repeat(64)),
        Just("A".repeat(64)),
        Just("é".repeat(32)),
        Just("0".repeat(65)),
        "[0-9a-f]{64}",
        ".{0,80}",
    ]
}

fn header() -> impl Strategy<Value = UploadHeader> {
    (
        prop_oneof![
            Just(0i32),
            1i32..=13,
            Just(14),
            Just(-1),
            Just(i32::MAX),
            Just(i32::MIN),
            any::<i32>()
        ],
        prop_oneof![Just(0u64), Just(1), Just(u64::MAX), any::<u64>()],
        wild_u64(),
        sha_like(),
        wild_u64(),
    )
        .prop_map(
            |(kind, round_id, total_size, sha256, offset)| UploadHeader {
                kind,
                round_id,
                total_size,
                sha256,
                offset,
            },
        )
}

/// What follows the header: chunks of random bytes, or messages out of
/// order (a second header, an empty message).
fn tail() -> impl Strategy<Value = Vec<UploadRequest>> {
    let message = prop_oneof![
        4 => prop::collection::vec(any::<u8>(), 0..64)
            .prop_map(|c| UploadRequest { msg: Some(upload_request::Msg::Chunk(c.into())) }),
        1 => header().prop_map(|h| UploadRequest { msg: Some(upload_request::Msg::Header(h)) }),
        1 => Just(UploadRequest { msg: None }),
    ];
    prop::collection::vec(message, 0..6)
}

/// One test runs both properties in turn: the allocation probe is
/// process-wide, so nothing else may run beside them.
#[test]
fn hostile_messages_get_clear_statuses_and_allocate_nothing_they_claim() {
    upload_headers_with_extreme_values_get_clear_statuses();
    raw_protobuf_garbage_on_every_unary_rpc_gets_a_clear_status();
    // The probe itself sees a large allocation.
    let big = vec![1u8; ALLOCATION_BOUND];
    assert!(LARGEST.load(Ordering::Relaxed) >= big.len());
}

fn upload_headers_with_extreme_values_get_clear_statuses() {
    let rt = tokio::runtime::Runtime::new().expect("runtime");
    let server = rt.block_on(TestServer::start());
    let (_, _, robot) = rt.block_on(server.robot("fuzzer"));
    LARGEST.store(0, Ordering::Relaxed);
    let mut runner = runner();
    let tried = Cell::new(0u32);
    let outcome = runner.run(&(prop::option::of(header()), tail()), |(header, tail)| {
        tried.set(tried.get() + 1);
        let mut messages: Vec<UploadRequest> = header
            .map(|h| UploadRequest {
                msg: Some(upload_request::Msg::Header(h)),
            })
            .into_iter()
            .collect();
        messages.extend(tail);
        let result = rt.block_on(
            robot
                .robot()
                .upload_artifact(futures::stream::iter(messages)),
        );
        match result {
            Ok(accepted) => Err(TestCaseError::fail(format!("accepted: {accepted:?}"))),
            Err(status) if CLEAR_CODES.contains(&status.code()) => Ok(()),
            Err(status) => Err(TestCaseError::fail(format!("unclear status {status:?}"))),
        }
    });
    outcome.expect("every hostile upload got a clear status");
    let tried = tried.get();
    assert_eq!(tried, cases(), "cases tried");
    let largest = LARGEST.load(Ordering::Relaxed);
    assert!(
        largest < ALLOCATION_BOUND,
        "largest allocation {largest} bytes"
    );
    // Nothing became visible, and the server still serves.
    assert_eq!(rt.block_on(server.count("artifacts")), 0);
    assert_eq!(rt.block_on(server.count("blobs")), 0);
    rt.block_on(robot.robot().who_am_i(pb::WhoAmIRequest {}))
        .expect("still serving");
    eprintln!(
        "hostile upload streams: {tried} tried, 0 accepted, 0 panics, largest allocation {largest} bytes"
    );
    rt.block_on(server.stop());
}

// ------------------------------------------------------------ raw protobuf bodies

/// Sends and receives message bodies as raw bytes.
#[derive(Debug, Clone, Copy, Default)]
struct RawCodec;

#[derive(Debug, Clone, Copy, Default)]
struct RawEncoder;

#[derive(Debug, Clone, Copy, Default)]
struct RawDecoder;

impl Codec for RawCodec {
    type Encode = Vec<u8>;
    type Decode = Vec<u8>;
    type Encoder = RawEncoder;
    type Decoder = RawDecoder;

    fn encoder(&mut self) -> RawEncoder {
        RawEncoder
    }

    fn decoder(&mut self) -> RawDecoder {
        RawDecoder
    }
}

impl Encoder for RawEncoder {
    type Item = Vec<u8>;
    type Error = tonic::Status;

    fn encode(&mut self, item: Vec<u8>, dst: &mut EncodeBuf<'_>) -> Result<(), tonic::Status> {
        use prost::bytes::BufMut;
        dst.put_slice(&item);
        Ok(())
    }
}

impl Decoder for RawDecoder {
    type Item = Vec<u8>;
    type Error = tonic::Status;

    fn decode(&mut self, src: &mut DecodeBuf<'_>) -> Result<Option<Vec<u8>>, tonic::Status> {
        use prost::bytes::Buf;
        let n = src.remaining();
        Ok(Some(src.copy_to_bytes(n).to_vec()))
    }
}

/// Unary RPCs a robot or operator can reach, by path; `true` = Admin.
/// `Admin.StartRound` (which builds the round's networks) and
/// `Admin.RevokeRobot` (which would lock the fuzzing robot out) are covered
/// by their own tests instead.
const UNARY: [(&str, bool); 18] = [
    ("/parl.v1.Parl/Register", false),
    ("/parl.v1.Parl/WhoAmI", false),
    ("/parl.v1.Parl/JoinRound", false),
    ("/parl.v1.Parl/GetRound", false),
    ("/parl.v1.Parl/PollWork", false),
    ("/parl.v1.Parl/CompleteWork", false),
    ("/parl.v1.Parl/FailWork", false),
    ("/parl.v1.Parl/SubmitLabels", false),
    ("/parl.v1.Parl/GetUploadStatus", false),
    ("/parl.v1.Parl/GetArtifact", false),
    ("/parl.v1.Parl/ListArtifacts", false),
    ("/parl.v1.Admin/GetRound", true),
    ("/parl.v1.Admin/AdvanceRound", true),
    ("/parl.v1.Admin/CreateWorkItem", true),
    ("/parl.v1.Admin/ListWorkItems", true),
    ("/parl.v1.Admin/CreateEnrollmentKey", true),
    ("/parl.v1.Admin/RevokeEnrollmentKey", true),
    ("/parl.v1.Admin/ListEnrollmentKeys", true),
];

/// Protobuf-shaped garbage: mostly well-formed fields (low field numbers,
/// varint or UTF-8 length-delimited, so many bodies decode and reach the
/// handlers with extreme values), some with other wire types, lying lengths
/// or random payloads, and plain random bytes.
fn body() -> impl Strategy<Value = Vec<u8>> {
    let wire = prop_oneof![4 => Just(0u8), 4 => Just(2u8), 1 => 0u8..6];
    let payload = prop_oneof![
        3 => "[ -~]{0,24}".prop_map(String::into_bytes),
        1 => prop::collection::vec(any::<u8>(), 0..24),
    ];
    let field = (1u32..7, wire, wild_u64(), payload).prop_map(|(number, wire, value, bytes)| {
        let mut out = Vec::new();
        put_varint(&mut out, u64::from(number << 3 | u32::from(wire)));
        match wire {
            0 => put_varint(&mut out, value),
            1 => out.extend_from_slice(&value.to_le_bytes()),
            2 => {
                put_varint(
                    &mut out,
                    if value % 7 == 0 {
                        value
                    } else {
                        bytes.len() as u64
                    },
                );
                out.extend_from_slice(&bytes);
            }
            5 => out.extend_from_slice(&(value as u32).to_le_bytes()),
            _ => out.extend_from_slice(&bytes),
        }
        out
    });
    prop_oneof![
        4 => prop::collection::vec(field, 0..8).prop_map(|f| f.concat()),
        1 => prop::collection::vec(any::<u8>(), 0..256),
    ]
}

fn put_varint(out: &mut Vec<u8>, mut value: u64) {
    while value >= 0x80 {
        out.push((value as u8) | 0x80);
        value >>= 7;
    }
    out.push(value as u8);
}

fn raw_protobuf_garbage_on_every_unary_rpc_gets_a_clear_status() {
    let rt = tokio::runtime::Runtime::new().expect("runtime");
    let server = rt.block_on(TestServer::start());
    let (_, token, _) = rt.block_on(server.robot("fuzzer"));
    let channel = rt
        .block_on(
            tonic::transport::Endpoint::from_shared(server.url.clone())
                .expect("url")
                .connect(),
        )
        .expect("connect");
    LARGEST.store(0, Ordering::Relaxed);
    let mut runner = runner();
    let tried = Cell::new(0u32);
    let decode_refusals = Cell::new(0u32);
    let strategy = (prop::sample::select(UNARY.to_vec()), body());
    let outcome = runner.run(&strategy, |((path, admin), body)| {
        tried.set(tried.get() + 1);
        let status = rt.block_on(async {
            let mut grpc = tonic::client::Grpc::new(channel.clone());
            grpc.ready()
                .await
                .map_err(|e| tonic::Status::unavailable(e.to_string()))?;
            let mut request = tonic::Request::new(body);
            let bearer = format!("Bearer {}", if admin { ADMIN_TOKEN } else { &token });
            request
                .metadata_mut()
                .insert("authorization", bearer.parse().expect("ascii"));
            grpc.unary(
                request,
                tonic::codegen::http::uri::PathAndQuery::from_static(path),
                RawCodec,
            )
            .await
            .map(|_| ())
        });
        match status {
            Ok(()) => Ok(()),
            Err(s) if CLEAR_CODES.contains(&s.code()) => Ok(()),
            // tonic's own refusal of an undecodable body.
            Err(s) if s.code() == Code::Internal && s.message().contains("decode") => {
                decode_refusals.set(decode_refusals.get() + 1);
                Ok(())
            }
            Err(s) => Err(TestCaseError::fail(format!("{path}: unclear status {s:?}"))),
        }
    });
    outcome.expect("every garbage body got a clear status");
    let (tried, decode_refusals) = (tried.get(), decode_refusals.get());
    assert_eq!(tried, cases(), "cases tried");
    let largest = LARGEST.load(Ordering::Relaxed);
    assert!(
        largest < ALLOCATION_BOUND,
        "largest allocation {largest} bytes"
    );
    eprintln!(
        "raw protobuf bodies: {tried} tried ({decode_refusals} undecodable), 0 panics, largest allocation {largest} bytes"
    );
    rt.block_on(server.stop());
}
