//! Security rules of `parl-server` against a real server on loopback (see
//! docs/security.md). Every refused call asserts its status code and that the
//! database did not change (a snapshot of every table, row by row).
//!
//! Per-peer limits: chunks per upload, open streams per robot, transfer slots
//! a stalled robot gives back, labels, free text and outputs per request,
//! message sizes refused before they are buffered, and map bundles held to a
//! frame limit and the round's frame size; lists answered page by page.

mod common;
mod security_common;

use std::time::Duration;

use common::*;
use futures::StreamExt;
use parl_proto::v1::{self as pb, ArtifactKind, UploadHeader};
use parl_test_support::map_bundle_of;
use security_common::*;
use tonic::Code;

#[tokio::test]
async fn a_million_chunk_upload_stops_at_the_chunk_limit_and_stores_nothing() {
    let server = TestServer::start().await;
    let (_, _, robot) = server.robot("chatty").await;
    let header = UploadHeader {
        kind: ArtifactKind::Metrics as i32,
        round_id: 0,
        total_size: 1 << 20,
        sha256: sha256_hex(b"whatever"),
        offset: 0,
    };
    // 10^6 empty chunks, generated lazily.
    let messages = futures::stream::iter(
        std::iter::once(pb::UploadRequest {
            msg: Some(pb::upload_request::Msg::Header(header)),
        })
        .chain((0..1_000_000).map(|_| pb::UploadRequest {
            msg: Some(pb::upload_request::Msg::Chunk(Default::default())),
        })),
    );
    let status = robot
        .robot()
        .upload_artifact(messages)
        .await
        .expect_err("refused");
    assert_eq!(status.code(), Code::ResourceExhausted, "{status:?}");
    assert!(status.message().contains("65536"), "{status:?}");
    server.assert_nothing_stored().await;
    server.stop().await;

    // With a small limit, 1-byte chunks: the staged bytes are deleted.
    let server = TestServer::start_with(|c| c.limits.max_chunks_per_upload = 16).await;
    let (_, _, robot) = server.robot("chatty").await;
    let bytes = format!(r#"{{"padding": "{}"}}"#, "x".repeat(40));
    let status = robot
        .robot()
        .upload_artifact(futures::stream::iter(upload_messages(
            ArtifactKind::Metrics,
            0,
            bytes.as_bytes(),
            1,
        )))
        .await
        .expect_err("refused");
    assert_eq!(status.code(), Code::ResourceExhausted, "{status:?}");
    server.assert_nothing_stored().await;
    upload(&robot, ArtifactKind::Metrics, 0, bytes.as_bytes())
        .await
        .expect("the same content in one chunk");
    server.stop().await;
}

#[tokio::test]
async fn open_streams_per_robot_are_limited() {
    let server = TestServer::start_with(|c| c.limits.max_streams_per_robot = 2).await;
    let (_, _, robot) = server.robot("greedy").await;
    let (_, _, other) = server.robot("modest").await;
    let sha = uploaded(&robot, ArtifactKind::Metrics, 0, br#"{"a": 1}"#).await;
    let mut r = robot.robot();
    let first = r
        .subscribe(pb::SubscribeRequest { round_id: 0 })
        .await
        .expect("1st");
    let _second = r
        .subscribe(pb::SubscribeRequest { round_id: 0 })
        .await
        .expect("2nd");
    let before = Snapshot::take(&server).await;
    let result = r.subscribe(pb::SubscribeRequest { round_id: 0 }).await;
    before
        .assert_refused("3rd Subscribe", result, Code::ResourceExhausted)
        .await;
    let result = download(&robot, &sha).await;
    before
        .assert_refused("download past the limit", result, Code::ResourceExhausted)
        .await;
    let result = upload(&robot, ArtifactKind::Metrics, 0, br#"{"b": 2}"#).await;
    before
        .assert_refused("upload past the limit", result, Code::ResourceExhausted)
        .await;
    // Another robot is not affected.
    other
        .robot()
        .subscribe(pb::SubscribeRequest { round_id: 0 })
        .await
        .expect("another robot");
    // Closing a stream frees its slot (the server notices the reset).
    drop(first);
    let mut freed = false;
    for _ in 0..400 {
        if r.subscribe(pb::SubscribeRequest { round_id: 0 })
            .await
            .is_ok()
        {
            freed = true;
            break;
        }
        tokio::time::sleep(Duration::from_millis(25)).await;
    }
    assert!(freed, "a closed stream's slot was never freed");
    server.stop().await;
}

#[tokio::test]
async fn a_stalled_transfer_gives_its_slot_to_waiting_robots() {
    // One transfer each way at a time, and 200 ms without progress frees a slot.
    let server = TestServer::start_with(|c| {
        c.limits.active_transfers = 1;
        c.limits.transfer_idle_ms = 200;
    })
    .await;
    let (_, _, stalled) = server.robot("stalled").await;
    let (_, _, other) = server.robot("other").await;
    let bytes = safetensors(&[("w", &[4 * 256, 1024])]); // 4 MiB
    let sha = uploaded(&other, ArtifactKind::EncoderUpdate, 0, &bytes).await;
    // The same content, stored once, is the stalled robot's own too.
    upload(&stalled, ArtifactKind::EncoderUpdate, 0, &bytes)
        .await
        .expect("upload");
    let patience = Duration::from_secs(20);

    // A robot opens a download and stops reading after the first message...
    let mut stuck = stalled
        .robot()
        .download_artifact(pb::DownloadRequest {
            sha256: sha.clone(),
            offset: 0,
        })
        .await
        .expect("open download")
        .into_inner();
    let first = stuck.next().await.expect("a message");
    // ...and another robot's download still completes.
    let (_, got) = tokio::time::timeout(patience, download(&other, &sha))
        .await
        .expect("a stalled download held the only slot")
        .expect("download");
    assert!(got == bytes, "downloaded bytes differ");

    // A robot sends an upload's header and first chunk, then nothing...
    let slow = safetensors(&[("w", &[2 * 256, 1024])]);
    let mut messages = upload_messages(ArtifactKind::EncoderUpdate, 0, &slow, 1 << 20).into_iter();
    let (feed, fed) = tokio::sync::mpsc::channel(8);
    for message in messages.by_ref().take(2) {
        feed.send(message).await.expect("queue");
    }
    let mut slow_robot = stalled.robot();
    let slow_upload = tokio::spawn(async move {
        slow_robot
            .upload_artifact(tokio_stream::wrappers::ReceiverStream::new(fed))
            .await
    });
    tokio::time::sleep(Duration::from_millis(100)).await;
    // ...and another robot's upload still completes.
    let other_bytes = safetensors(&[("w", &[256, 1024]), ("b", &[8])]);
    tokio::time::timeout(
        patience,
        upload(&other, ArtifactKind::EncoderUpdate, 0, &other_bytes),
    )
    .await
    .expect("a stalled upload held the only slot")
    .expect("upload");

    // Both stalled transfers finish once their robot moves again.
    for message in messages {
        feed.send(message).await.expect("queue");
    }
    drop(feed);
    let response = tokio::time::timeout(patience, slow_upload)
        .await
        .expect("the resumed upload finishes")
        .expect("task")
        .expect("upload")
        .into_inner();
    assert_eq!(response.artifact.expect("info").size, slow.len() as u64);
    let mut rest = Vec::new();
    for message in std::iter::once(first).chain(
        tokio::time::timeout(patience, stuck.collect::<Vec<_>>())
            .await
            .expect("the resumed download finishes"),
    ) {
        if let Some(pb::download_response::Msg::Chunk(c)) = message.expect("no error").msg {
            rest.extend_from_slice(&c);
        }
    }
    assert!(rest == bytes, "the resumed download's bytes differ");
    server.stop().await;
}

#[tokio::test]
async fn labels_per_request_free_text_and_outputs_are_limited() {
    let server = TestServer::start_with(|c| {
        c.limits.max_labels_per_request = 2;
        c.limits.max_text_bytes = 1024;
        c.limits.max_outputs_per_completion = 4;
    })
    .await;
    let (_, _, robot) = server.robot("labeller").await;
    let (round, _) = labelling_round(&server, &[&robot], 3).await;
    let task = poll(&robot, round).await.expect("task");
    let label = |frame_index| pb::Label {
        frame_index,
        torque: 0.5,
    };
    let mut c = robot.robot();
    let before = Snapshot::take(&server).await;
    let result = c
        .submit_labels(pb::SubmitLabelsRequest {
            work_id: task.id,
            labels: vec![label(0), label(1), label(2)],
        })
        .await;
    before
        .assert_refused("3 labels, limit 2", result, Code::ResourceExhausted)
        .await;
    let result = c
        .fail_work(pb::FailWorkRequest {
            work_id: task.id,
            reason: "r".repeat(1025),
            permanent: false,
        })
        .await;
    before
        .assert_refused("long reason", result, Code::InvalidArgument)
        .await;
    let result = c
        .complete_work(pb::CompleteWorkRequest {
            work_id: task.id,
            outputs: Vec::new(),
            result_json: format!(r#"{{"x": "{}"}}"#, "y".repeat(1024)),
        })
        .await;
    before
        .assert_refused("long result_json", result, Code::InvalidArgument)
        .await;
    let result = c
        .complete_work(pb::CompleteWorkRequest {
            work_id: task.id,
            outputs: vec![sha256_hex(b"o"); 5],
            result_json: String::new(),
        })
        .await;
    before
        .assert_refused("5 outputs, limit 4", result, Code::InvalidArgument)
        .await;
    let accepted = c
        .submit_labels(pb::SubmitLabelsRequest {
            work_id: task.id,
            labels: vec![label(0), label(2)],
        })
        .await
        .expect("within the limit")
        .into_inner()
        .accepted;
    assert_eq!(accepted, 2);
    server.stop().await;
}

#[tokio::test]
async fn oversized_messages_are_refused_before_they_are_buffered() {
    let server = TestServer::start().await;
    let (_, token, _) = server.robot("big").await;
    // A raw client without the client library's own size limit.
    let channel = tonic::transport::Endpoint::from_shared(server.url.clone())
        .expect("url")
        .connect()
        .await
        .expect("connect");
    let bearer: tonic::metadata::MetadataValue<tonic::metadata::Ascii> =
        format!("Bearer {token}").parse().expect("ascii");
    let mut raw = pb::parl_client::ParlClient::with_interceptor(
        channel,
        move |mut r: tonic::Request<()>| -> Result<tonic::Request<()>, tonic::Status> {
            r.metadata_mut().insert("authorization", bearer.clone());
            Ok(r)
        },
    );
    let before = Snapshot::take(&server).await;

    // A unary message over the limit: tonic refuses it unread.
    let labels = vec![
        pb::Label {
            frame_index: 1,
            torque: 0.5
        };
        200_000
    ];
    let result = raw
        .submit_labels(pb::SubmitLabelsRequest { work_id: 1, labels })
        .await;
    before
        .assert_refused("2 MB unary message", result, Code::OutOfRange)
        .await;

    // An upload chunk message over the limit: the upload is refused.
    let bytes = vec![b' '; 3 << 20];
    let result = raw
        .upload_artifact(futures::stream::iter(upload_messages(
            ArtifactKind::Metrics,
            0,
            &bytes,
            2 << 20,
        )))
        .await;
    before
        .assert_refused("2 MiB chunk message", result, Code::ResourceExhausted)
        .await;
    // A chunk within the message limit but over 1 MiB: INVALID_ARGUMENT.
    let result = raw
        .upload_artifact(futures::stream::iter(upload_messages(
            ArtifactKind::Metrics,
            0,
            &bytes,
            (1 << 20) + 1,
        )))
        .await;
    before
        .assert_refused("1 MiB + 1 chunk", result, Code::InvalidArgument)
        .await;

    // Metadata past the header-list limit never reaches a handler.
    let mut request = tonic::Request::new(pb::WhoAmIRequest {});
    request
        .metadata_mut()
        .insert("x-padding", "p".repeat(64 << 10).parse().expect("ascii"));
    raw.who_am_i(request).await.expect_err("oversized metadata");
    before.assert_unchanged("oversized messages").await;
    // And the server still serves.
    who_am_i(&server.connect(Some(&token)).await, "still serving").await;
    server.stop().await;
}

#[tokio::test]
async fn map_bundles_past_the_frame_limit_or_of_another_size_than_the_rounds_are_refused() {
    let server = TestServer::start_with(|c| c.limits.max_bundle_frames = 3).await;
    let (_, _, robot) = server.robot("alice").await;
    let admin = server.admin().await;
    let round = start_round_with(
        &admin,
        pb::RoundConfig {
            image_height: 16,
            image_width: 32,
            ..Default::default()
        },
    )
    .await
    .id;
    join(&robot, round).await;
    uploaded(&robot, ArtifactKind::MapBundle, round, &map_bundle(3, None)).await;

    let before = Snapshot::take(&server).await;
    let result = upload(&robot, ArtifactKind::MapBundle, round, &map_bundle(4, None)).await;
    before
        .assert_refused_saying(
            "4 frames, 3 allowed",
            result,
            Code::InvalidArgument,
            "4 frames exceed the limit of 3",
        )
        .await;

    let small = map_bundle_of(
        8,
        8,
        vec![(image::GrayImage::new(8, 8), image::ImageBuffer::new(8, 8))],
    );
    let before = Snapshot::take(&server).await;
    let result = upload(&robot, ArtifactKind::MapBundle, round, &small).await;
    before
        .assert_refused_saying(
            "8x8 frames in a 32x16 round",
            result,
            Code::InvalidArgument,
            "the round's are 32x16",
        )
        .await;
    server.stop().await;
}

#[tokio::test]
async fn register_calls_per_peer_are_limited_whatever_the_key() {
    let server = TestServer::start_with(|c| c.limits.register_per_minute = 3).await;
    let register = |key: &'static str| {
        let server = &server;
        async move {
            server
                .connect(None)
                .await
                .robot()
                .register(pb::RegisterRequest {
                    enrollment_key: key.into(),
                    name: "mallory".into(),
                })
                .await
        }
    };
    // An operator call opens the database (the server connects lazily).
    server
        .admin()
        .await
        .operator()
        .list_robots(pb::ListRobotsRequest::default())
        .await
        .expect("list robots");
    let before = Snapshot::take(&server).await;
    for _ in 0..3 {
        let result = register("wrong").await;
        before
            .assert_refused("a wrong key", result, Code::Unauthenticated)
            .await;
    }
    let result = register("wrong").await;
    before
        .assert_refused_saying(
            "a 4th Register in a minute",
            result,
            Code::ResourceExhausted,
            "more than 3 Register calls a minute from 127.0.0.1",
        )
        .await;
    // The budget is the peer's, not the key's: a right key waits too.
    let result = register(ENROLLMENT_KEY).await;
    before
        .assert_refused(
            "a right key past the limit",
            result,
            Code::ResourceExhausted,
        )
        .await;
    server.stop().await;
}

#[tokio::test]
async fn lists_past_one_message_come_page_by_page_each_entry_once() {
    let server = TestServer::start().await;
    let admin = server.admin().await;
    // An operator call opens the database (the server connects lazily).
    admin.operator_robots().await.expect("list robots");
    // 25,000 robots with 48-character names: about 1.4 MB as one answer,
    // past the 1 MiB message cap.
    const ROBOTS: i64 = 25_000;
    let pool = server.db().await;
    sqlx::query(
        "WITH RECURSIVE n(i) AS (SELECT 1 UNION ALL SELECT i + 1 FROM n WHERE i < ?)
         INSERT INTO robots (name, token_sha256, created_at)
         SELECT printf('robot-%042d', i), randomblob(32), 0 FROM n",
    )
    .bind(ROBOTS)
    .execute(&pool)
    .await
    .expect("insert robots");
    pool.close().await;

    let page = |size: i32, token: &str| {
        let mut operator = admin.operator();
        let request = pb::ListRobotsRequest {
            page_size: size,
            page_token: token.into(),
        };
        async move { operator.list_robots(request).await }
    };
    // Unsized, the server's default page; oversized, capped at 1,000.
    let first = page(0, "").await.expect("default page").into_inner();
    assert_eq!(first.robots.len(), 100);
    assert!(!first.next_page_token.is_empty());
    let big = page(1_000_000, "").await.expect("big page").into_inner();
    assert_eq!(big.robots.len(), 1000);

    let mut ids = Vec::new();
    let mut token = String::new();
    let mut pages = 0;
    loop {
        let answer = page(1000, &token).await.expect("page").into_inner();
        ids.extend(answer.robots.iter().map(|r| r.client_id));
        pages += 1;
        if answer.next_page_token.is_empty() {
            break;
        }
        token = answer.next_page_token;
    }
    assert_eq!(pages, 25);
    let expected: Vec<u64> = (1..=ROBOTS as u64).collect();
    assert_eq!(ids, expected, "every robot once, by id");
    assert_eq!(
        admin.operator_robots().await.expect("every page").len(),
        ROBOTS as usize
    );

    // A token of another list, an invented one and a negative size are refused.
    let before = Snapshot::take(&server).await;
    let request = pb::ListEnrollmentKeysRequest {
        page_size: 10,
        page_token: first.next_page_token.clone(),
    };
    let result = admin.operator().list_enrollment_keys(request).await;
    before
        .assert_refused_saying(
            "a robots token on enrollment keys",
            result,
            Code::InvalidArgument,
            "belongs to another request",
        )
        .await;
    let result = page(10, "not-a-token").await;
    before
        .assert_refused_saying(
            "an invented token",
            result,
            Code::InvalidArgument,
            "not a token this server issued",
        )
        .await;
    let result = page(-1, "").await;
    before
        .assert_refused_saying("page_size -1", result, Code::InvalidArgument, "negative")
        .await;
    server.stop().await;
}

#[tokio::test]
async fn artifact_pages_keep_their_filter_and_the_robots_own_references() {
    let server = TestServer::start().await;
    let (_, _, alice) = server.robot("alice").await;
    let (_, _, bob) = server.robot("bob").await;
    for i in 0..5 {
        upload(
            &alice,
            ArtifactKind::Metrics,
            0,
            format!("{{\"i\": {i}}}").as_bytes(),
        )
        .await
        .expect("alice's metrics");
    }
    upload(&bob, ArtifactKind::Metrics, 0, b"{\"bob\": 1}")
        .await
        .expect("bob's metrics");

    let list = |conn: &parl_client::Connection, kind: ArtifactKind, token: String| {
        let mut robot = conn.robot();
        let request = pb::ListArtifactsRequest {
            kind: kind as i32,
            page_size: 2,
            page_token: token,
            ..Default::default()
        };
        async move { robot.list_artifacts(request).await.map(|r| r.into_inner()) }
    };
    let mut sizes = Vec::new();
    let mut seen = Vec::new();
    let mut token = String::new();
    loop {
        let answer = list(&alice, ArtifactKind::Metrics, token)
            .await
            .expect("page");
        sizes.push(answer.artifacts.len());
        seen.extend(answer.artifacts.into_iter().map(|a| a.sha256));
        token = answer.next_page_token;
        if token.is_empty() {
            break;
        }
    }
    assert_eq!(sizes, [2, 2, 1], "alice's five, two a page, none of bob's");
    let mut unique = seen.clone();
    unique.sort();
    unique.dedup();
    assert_eq!(unique.len(), 5, "each once: {seen:?}");

    // A token keeps its filter: asking another kind with it is refused.
    let first = list(&alice, ArtifactKind::Metrics, String::new())
        .await
        .expect("first page");
    let before = Snapshot::take(&server).await;
    let result = list(&alice, ArtifactKind::MapBundle, first.next_page_token).await;
    before
        .assert_refused_saying(
            "a Metrics token asking for map bundles",
            result,
            Code::InvalidArgument,
            "belongs to another request",
        )
        .await;
    server.stop().await;
}

/// A TCP relay in front of a server that can stop moving bytes either way
/// while keeping both sockets open: a link gone half-open (a robot out of
/// radio range, a NAT that dropped its mapping).
struct FreezingRelay {
    url: String,
    frozen: std::sync::Arc<std::sync::atomic::AtomicBool>,
    task: tokio::task::JoinHandle<()>,
}

impl FreezingRelay {
    async fn start(target: std::net::SocketAddr) -> Self {
        let listener = tokio::net::TcpListener::bind("127.0.0.1:0")
            .await
            .expect("bind relay");
        let url = format!("http://{}", listener.local_addr().expect("addr"));
        let frozen = std::sync::Arc::new(std::sync::atomic::AtomicBool::new(false));
        let task = tokio::spawn({
            let frozen = frozen.clone();
            async move {
                while let Ok((robot, _)) = listener.accept().await {
                    let server = tokio::net::TcpStream::connect(target)
                        .await
                        .expect("relay to the server");
                    let (robot_in, robot_out) = robot.into_split();
                    let (server_in, server_out) = server.into_split();
                    tokio::spawn(pump(robot_in, server_out, frozen.clone()));
                    tokio::spawn(pump(server_in, robot_out, frozen.clone()));
                }
            }
        });
        Self { url, frozen, task }
    }

    fn freeze(&self) {
        self.frozen.store(true, std::sync::atomic::Ordering::SeqCst);
    }
}

impl Drop for FreezingRelay {
    fn drop(&mut self) {
        self.task.abort();
    }
}

/// Copies `from` to `to` until either closes; once `frozen`, it holds what
/// it read and reads no more, keeping both sockets open.
async fn pump(
    mut from: tokio::net::tcp::OwnedReadHalf,
    mut to: tokio::net::tcp::OwnedWriteHalf,
    frozen: std::sync::Arc<std::sync::atomic::AtomicBool>,
) {
    use tokio::io::{AsyncReadExt, AsyncWriteExt};
    let mut buf = vec![0u8; 64 << 10];
    loop {
        let n = match from.read(&mut buf).await {
            Ok(0) | Err(_) => return,
            Ok(n) => n,
        };
        while frozen.load(std::sync::atomic::Ordering::SeqCst) {
            tokio::time::sleep(Duration::from_millis(20)).await;
        }
        if to.write_all(&buf[..n]).await.is_err() {
            return;
        }
    }
}

#[tokio::test]
async fn a_half_open_link_is_dropped_by_keepalive_and_gives_back_its_streams() {
    let server = TestServer::start_with_metrics(|c| {
        c.limits.keepalive_interval_ms = 200;
        c.limits.keepalive_timeout_ms = 200;
    })
    .await;
    let page_at = server.metrics.expect("metrics");
    let (_, token, _) = server.robot("walkabout").await;
    let relay = FreezingRelay::start(server.addr).await;
    let robot = parl_client::Connection::connect(&relay.url, Some(&token))
        .await
        .expect("connect through the relay");
    let _work = robot
        .robot()
        .subscribe(pb::SubscribeRequest { round_id: 0 })
        .await
        .expect("subscribe");
    let connected = || async { metric(&scrape_metrics(page_at).await.1, "parl_robots_connected") };
    assert_eq!(connected().await, 1.0);

    relay.freeze();
    let mut waited = Duration::ZERO;
    while connected().await != 0.0 {
        assert!(
            waited < PATIENCE,
            "the half-open link still holds its stream after {waited:?}"
        );
        tokio::time::sleep(Duration::from_millis(50)).await;
        waited += Duration::from_millis(50);
    }
    drop(robot);
    server.stop().await;
}

#[tokio::test]
async fn unary_calls_meet_their_deadline_while_uploads_run_as_long_as_they_move() {
    let server = TestServer::start_with(|c| c.limits.request_timeout_ms = 1).await;
    let admin = server.admin().await;
    // Three 1 MiB chunks through SQLite: far more than 1 ms, and not cut.
    let json = format!(r#"{{"note": "{}"}}"#, "a".repeat(3 << 20));
    admin_upload(&admin, ArtifactKind::Metrics, 0, json.as_bytes()).await;
    // StartRound builds the round's networks: far more than 1 ms.
    let result = admin
        .operator()
        .start_round(pb::StartRoundRequest::default())
        .await;
    let status = result.expect_err("past the deadline");
    assert_eq!(status.code(), Code::DeadlineExceeded, "{status:?}");
    assert!(
        status.message().contains("request_timeout_ms"),
        "{status:?}"
    );
    server.stop().await;
}

#[tokio::test]
async fn connections_past_the_cap_wait_until_one_closes() {
    let server = TestServer::start_with(|c| c.limits.max_connections = 1).await;
    let first = server.admin().await;
    first
        .operator_robots()
        .await
        .expect("the first connection is served");
    let second = server.admin().await;
    let waiting = tokio::spawn(async move { second.operator_robots().await.map(|r| r.len()) });
    tokio::time::sleep(Duration::from_millis(500)).await;
    assert!(
        !waiting.is_finished(),
        "a second connection was served past a cap of 1"
    );
    drop(first);
    let served = tokio::time::timeout(PATIENCE, waiting)
        .await
        .expect("served once the first closed")
        .expect("join");
    assert_eq!(served.expect("list robots"), 0);
    server.stop().await;
}

#[tokio::test]
async fn a_robot_trickling_on_every_stream_leaves_the_slots_to_others() {
    // Two slots each way, one per robot, rates judged over 1 s; a byte every
    // 0.5 s never idles a slot for transfer_idle_ms (2 s).
    let server = TestServer::start_with(|c| {
        c.limits.active_transfers = 2;
        c.limits.transfer_slots_per_robot = 1;
        c.limits.transfer_rate_window_ms = 1000;
    })
    .await;
    let (_, _, hostile) = server.robot("trickler").await;
    let (_, _, other) = server.robot("other").await;
    let bytes = safetensors(&[("w", &[256, 1024])]); // 1 MiB
    let sha = uploaded(&other, ArtifactKind::EncoderUpdate, 0, &bytes).await;

    // Every stream the trickler may open: a byte of its upload every 0.5 s.
    let streams = 16;
    let mut trickles = Vec::new();
    for i in 0..streams {
        let json = format!(r#"{{"stream": {i}, "pad": "{}"}}"#, "x".repeat(40));
        let messages = upload_messages(ArtifactKind::Metrics, 0, json.as_bytes(), 1);
        let slow = futures::stream::iter(messages).then(|message| async move {
            tokio::time::sleep(Duration::from_millis(500)).await;
            message
        });
        let mut robot = hostile.robot();
        trickles.push(tokio::spawn(
            async move { robot.upload_artifact(slow).await },
        ));
    }
    tokio::time::sleep(Duration::from_millis(200)).await;

    // Another robot's 1 MiB upload and download go through meanwhile.
    let started = std::time::Instant::now();
    let other_bytes = safetensors(&[("w", &[256, 1024]), ("b", &[4])]);
    tokio::time::timeout(
        PATIENCE,
        upload(&other, ArtifactKind::EncoderUpdate, 0, &other_bytes),
    )
    .await
    .expect("the trickler held every upload slot")
    .expect("upload");
    let (_, got) = tokio::time::timeout(PATIENCE, download(&other, &sha))
        .await
        .expect("the trickler held every download slot")
        .expect("download");
    assert!(got == bytes);
    eprintln!(
        "1 MiB up and down beside {streams} trickling streams: {:.2} s",
        started.elapsed().as_secs_f64()
    );

    // The trickle that holds a slot for a whole window is ended, resumable.
    let mut waited = Duration::ZERO;
    while !trickles.iter().any(|t| t.is_finished()) {
        assert!(waited < PATIENCE, "no trickling upload ended in {waited:?}");
        tokio::time::sleep(Duration::from_millis(50)).await;
        waited += Duration::from_millis(50);
    }
    let mut aborted = 0;
    for trickle in trickles {
        trickle.abort();
        if let Ok(Err(status)) = trickle.await {
            assert_eq!(status.code(), Code::Aborted, "{status:?}");
            assert!(
                status.message().contains("min_transfer_bytes_per_s")
                    && status.message().contains("resume from offset"),
                "{status:?}"
            );
            aborted += 1;
        }
    }
    assert!(aborted >= 1, "no trickling upload was ended for its rate");
    server.stop().await;
}

#[tokio::test]
async fn a_robot_holds_at_most_its_round_quota_staged_uploads_included() {
    const MIB: usize = 1 << 20;
    let server =
        TestServer::start_with(|c| c.limits.robot_round_quota_bytes = 5 * MIB as u64).await;
    let (_, _, robot) = server.robot("hoarder").await;
    let (_, _, other) = server.robot("other").await;
    let note = |tag: &str| format!(r#"{{"{tag}": "{}"}}"#, "a".repeat(2 * MIB)).into_bytes();

    upload(&robot, ArtifactKind::Metrics, 0, &note("a"))
        .await
        .expect("2 MiB of 5");
    // A second upload that stops after its first chunk stays staged, and counts.
    let staged = note("b");
    let first_chunk = upload_messages(ArtifactKind::Metrics, 0, &staged, MIB)
        .into_iter()
        .take(2);
    let broken = robot
        .robot()
        .upload_artifact(futures::stream::iter(first_chunk))
        .await;
    assert_eq!(
        broken.expect_err("ended early").code(),
        Code::InvalidArgument
    );

    let before = Snapshot::take(&server).await;
    let result = upload(&robot, ArtifactKind::Metrics, 0, &note("c")).await;
    before
        .assert_refused_saying(
            "2 MiB more on 4 MiB held",
            result,
            Code::ResourceExhausted,
            "limits.robot_round_quota_bytes",
        )
        .await;
    // Another robot has a quota of its own.
    upload(&other, ArtifactKind::Metrics, 0, &note("c"))
        .await
        .expect("another robot's 2 MiB");
    server.stop().await;
}

#[tokio::test]
async fn dataset_stats_with_a_quality_filter_that_cannot_judge_are_refused() {
    let server = TestServer::start().await;
    let (_, _, robot) = server.robot("alice").await;
    let admin = server.admin().await;
    let round = start_round_with(&admin, pb::RoundConfig::default())
        .await
        .id;
    join(&robot, round).await;
    let stats = |covariance: &str, threshold: f32| {
        format!(
            r#"{{"train_frames": 12, "style_filter": {{"colours": {{"classes": [{{"class": 0,
            "pixels": 640, "mean": [0.1, -0.2, 0.3], "covariance": {covariance}}}]}},
            "threshold": {threshold}, "quantile": 0.15, "calibration_paintings": 20}}}}"#
        )
    };
    let positive = "[0.01, 0, 0, 0, 0.02, 0, 0, 0, 0.03]";
    uploaded(
        &robot,
        ArtifactKind::DatasetStats,
        round,
        stats(positive, 0.4).as_bytes(),
    )
    .await;

    for (what, bytes, says) in [
        (
            "a singular covariance",
            stats("[0, 0, 0, 0, 0, 0, 0, 0, 0]", 0.4),
            "covariance is not symmetric positive definite",
        ),
        (
            "a threshold above 1",
            stats(positive, 1.5),
            "threshold 1.5 is not in [0, 1]",
        ),
        (
            "no colours",
            r#"{"style_filter": {"threshold": 0.4}}"#.to_owned(),
            "style_filter",
        ),
    ] {
        let before = Snapshot::take(&server).await;
        let result = upload(&robot, ArtifactKind::DatasetStats, round, bytes.as_bytes()).await;
        before
            .assert_refused_saying(what, result, Code::InvalidArgument, says)
            .await;
    }
    server.stop().await;
}
