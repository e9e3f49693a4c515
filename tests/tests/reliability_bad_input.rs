//! Bad input (issue 6, part 1): a proptest suite over the service's request decoding, more
//! than 100,000 cases in all. Each case must be refused with the one typed error it earns, or
//! accepted with every invariant intact (the decoder harness in `fuzz/src/lib.rs`, shared with
//! the fuzz target, checks views inside the slice, finite proprio, query points on their class).
//! The last test sends generated requests through a real `Server` over real shared memory and
//! checks every answer's status against the decoder's.
//!
//! Case counts: `SAMTM_PROPTEST_SCALE` (default 1.0) multiplies them.

#![allow(clippy::unwrap_used)] // tests: a failed unwrap is a failed test

#[path = "../../fuzz/src/lib.rs"]
#[allow(dead_code)]
mod decoder;
mod reliability_support;

use std::cell::{Cell, RefCell};
use std::sync::atomic::Ordering;
use std::time::{Duration, Instant};

use decoder::{header_from_bytes, Accepted, Decoder, Refusal, HEADER_LEN};
use proptest::prelude::*;
use proptest::test_runner::{Config, TestRunner};
use samtm_sampler::SamplingConfig;
use samtm_service::{NoopEngine, Server, ServiceConfig, WaitMode};
use samtm_shm_schemas::client_to_service::{
    FLAG_EPISODE_START, FLAG_OVERRIDE_DECAY, NO_SEGMENTATION, TASK_EMBEDDING, TASK_TEXT,
};
use samtm_shm_schemas::payload::{RequestLayout, TaskSpec, ViewSpec};
use samtm_shm_schemas::validate::ValidationError;
use samtm_shm_schemas::{RequestHeader, RequestKind, Status, ViewRole, PROTOCOL_VERSION};

fn cases(n: u32) -> u32 {
    let scale: f64 = std::env::var("SAMTM_PROPTEST_SCALE")
        .ok()
        .and_then(|s| s.parse().ok())
        .unwrap_or(1.0);
    ((n as f64 * scale) as u32).max(1)
}

fn runner(n: u32) -> TestRunner {
    TestRunner::new(Config {
        cases: cases(n),
        failure_persistence: None,
        max_shrink_iters: 2000,
        ..Config::default()
    })
}

/// A well-formed request for the test checkpoint's shape: external view with a mask, wrist
/// view without, 9 proprio values; labels drawn from 0..=max_label (4.. are unknown classes).
#[derive(Debug, Clone)]
struct Request {
    header: RequestHeader,
    slice: Vec<u8>,
}

fn valid_request(max_label: u8) -> impl Strategy<Value = Request> {
    (
        1u32..=40,
        1u32..=40,
        1u32..=24,
        1u32..=24,
        any::<u64>(),
        any::<u64>(),
        0..=max_label,
    )
        .prop_flat_map(move |(w, h, ww, wh, session, step, fill)| {
            let px = (w * h) as usize;
            (
                Just((w, h, ww, wh, session, step)),
                proptest::collection::vec(prop_oneof![3 => Just(fill), 1 => 0..=max_label], px),
                proptest::collection::vec(-100.0f32..100.0, 9),
            )
        })
        .prop_map(|((w, h, ww, wh, session, step), seg, proprio)| {
            let views = [
                ViewSpec {
                    role: ViewRole::External,
                    width: w,
                    height: h,
                    has_segmentation: true,
                },
                ViewSpec {
                    role: ViewRole::Wrist,
                    width: ww,
                    height: wh,
                    has_segmentation: false,
                },
            ];
            let layout = RequestLayout::plan(&views, 9, TaskSpec::None).expect("valid plan");
            let mut header = RequestHeader {
                session_id: session,
                step_index: step >> 2,
                ..RequestHeader::default()
            };
            layout.fill_header(&mut header);
            let mut slice = vec![0u8; layout.total_len];
            for (i, b) in slice.iter_mut().enumerate() {
                *b = (i * 31 % 251) as u8;
            }
            let seg_at = header.views[0].seg_offset as usize;
            slice[seg_at..seg_at + seg.len()].copy_from_slice(&seg);
            for (i, v) in proprio.iter().enumerate() {
                let at = layout.proprio_offset + 4 * i;
                slice[at..at + 4].copy_from_slice(&v.to_le_bytes());
            }
            Request { header, slice }
        })
}

fn set_proprio(r: &mut Request, i: usize, v: f32) {
    let at = r.header.proprio_offset as usize + 4 * i;
    r.slice[at..at + 4].copy_from_slice(&v.to_le_bytes());
}

fn non_finite() -> impl Strategy<Value = f32> {
    prop_oneof![
        Just(f32::NAN),
        Just(f32::INFINITY),
        Just(f32::NEG_INFINITY),
        any::<u32>().prop_map(|b| f32::from_bits(b | 0x7f80_0000))
    ]
}

#[test]
fn valid_requests_are_accepted_with_points_on_known_classes() {
    let d = RefCell::new(Decoder::pull_cube_tool());
    runner(12_000)
        .run(&valid_request(6), |r| {
            let out = d.borrow_mut().decode(&r.header, &r.slice);
            prop_assert!(matches!(out, Ok(Accepted::Step { .. })), "{out:?}");
            Ok(())
        })
        .unwrap();
}

#[test]
fn segmentation_with_only_unknown_classes_falls_back_to_the_grid() {
    let d = RefCell::new(Decoder::pull_cube_tool());
    let strategy = (
        valid_request(0),
        proptest::collection::vec(4u8..=255, 1..8),
        any::<u64>(),
    );
    runner(8_000)
        .run(&strategy, |(mut r, classes, pick)| {
            let at = r.header.views[0].seg_offset as usize;
            let n = (r.header.views[0].width * r.header.views[0].height) as usize;
            for (i, b) in r.slice[at..at + n].iter_mut().enumerate() {
                *b = classes[(i + pick as usize) % classes.len()];
            }
            // Unknown classes are background by the sampler's rule: no point may land on one.
            prop_assert_eq!(
                d.borrow_mut().decode(&r.header, &r.slice),
                Ok(Accepted::Step { mask_points: 0 })
            );
            Ok(())
        })
        .unwrap();
}

#[test]
fn non_finite_proprio_or_embedding_is_refused() {
    let d = RefCell::new(Decoder::pull_cube_tool());
    runner(12_000)
        .run(
            &(valid_request(3), 0usize..9, non_finite(), any::<bool>()),
            |(mut r, i, v, in_task)| {
                if in_task {
                    // Append a 4-value task embedding with one bad value.
                    let at = r.slice.len();
                    r.slice.extend_from_slice(&[0u8; 16]);
                    r.slice[at + 4 * (i % 4)..at + 4 * (i % 4) + 4]
                        .copy_from_slice(&v.to_le_bytes());
                    r.header.task_kind = TASK_EMBEDDING;
                    r.header.task_offset = at as u32;
                    r.header.task_len = 16;
                    prop_assert_eq!(
                        d.borrow_mut().decode(&r.header, &r.slice),
                        Err(Refusal::Validation(ValidationError::NonFinite(
                            "task embedding"
                        )))
                    );
                } else {
                    set_proprio(&mut r, i, v);
                    prop_assert_eq!(
                        d.borrow_mut().decode(&r.header, &r.slice),
                        Err(Refusal::Validation(ValidationError::NonFinite("proprio")))
                    );
                }
                Ok(())
            },
        )
        .unwrap();
}

#[test]
fn wrong_protocol_versions_and_kinds_are_refused() {
    let d = RefCell::new(Decoder::pull_cube_tool());
    let version = any::<u32>().prop_filter("not ours", |v| *v != PROTOCOL_VERSION);
    runner(8_000)
        .run(
            &(valid_request(3), version, 4u32.., any::<bool>()),
            |(mut r, v, kind, bad_version)| {
                if bad_version {
                    r.header.protocol_version = v;
                    let out = d.borrow_mut().decode(&r.header, &r.slice);
                    prop_assert_eq!(
                        out.as_ref().map_err(Refusal::status),
                        Err(Status::VersionMismatch)
                    );
                } else {
                    r.header.kind = kind;
                    prop_assert_eq!(
                        d.borrow_mut().decode(&r.header, &r.slice),
                        Err(Refusal::Validation(ValidationError::Kind(kind)))
                    );
                }
                Ok(())
            },
        )
        .unwrap();
}

#[test]
fn wrong_dimensions_are_refused() {
    let d = RefCell::new(Decoder::pull_cube_tool());
    runner(12_000)
        .run(
            &(valid_request(3), 0u8..4, any::<u32>()),
            |(mut r, what, x)| {
                let out = match what {
                    0 => {
                        let n = x % 12;
                        r.header.num_views = n;
                        let out = d.borrow_mut().decode(&r.header, &r.slice);
                        match n {
                            0 | 5.. => prop_assert_eq!(
                                &out,
                                &Err(Refusal::Validation(ValidationError::ViewCount(n)))
                            ),
                            2 => prop_assert!(out.is_ok(), "{:?}", out),
                            _ => prop_assert!(
                                matches!(
                                    out,
                                    Err(Refusal::ViewCount { want: 2, .. })
                                        | Err(Refusal::Validation(_))
                                ),
                                "{:?}",
                                out
                            ),
                        }
                        out
                    }
                    1 => {
                        let role = x % 5;
                        r.header.views[1].role = role;
                        let out = d.borrow_mut().decode(&r.header, &r.slice);
                        match role {
                            0 => prop_assert_eq!(&out, &Err(Refusal::Role(1))),
                            1 => prop_assert!(out.is_ok(), "{:?}", out),
                            _ => prop_assert_eq!(
                                &out,
                                &Err(Refusal::Validation(ValidationError::Role(1, role)))
                            ),
                        }
                        out
                    }
                    2 => {
                        let len = x % 9; // fewer values than the model takes: still inside the slice
                        r.header.proprio_len = len;
                        let out = d.borrow_mut().decode(&r.header, &r.slice);
                        prop_assert_eq!(
                            &out,
                            &Err(Refusal::Proprio {
                                got: len as usize,
                                want: 9
                            })
                        );
                        out
                    }
                    _ => {
                        let len = 65 + x % 1000;
                        r.header.proprio_len = len;
                        let out = d.borrow_mut().decode(&r.header, &r.slice);
                        prop_assert_eq!(
                            &out,
                            &Err(Refusal::Validation(ValidationError::Proprio(len)))
                        );
                        out
                    }
                };
                let _ = out;
                Ok(())
            },
        )
        .unwrap();
}

#[test]
fn oversized_or_empty_views_are_refused() {
    let d = RefCell::new(Decoder::pull_cube_tool());
    let size = prop_oneof![
        Just((0u32, 10u32)),
        Just((10, 0)),
        (641u32.., 1u32..=480),
        (1u32..=640, 481u32..),
        (any::<u32>(), any::<u32>())
    ];
    runner(10_000)
        .run(
            &(valid_request(3), 0usize..2, size),
            |(mut r, v, (w, h))| {
                r.header.views[v].width = w;
                r.header.views[v].height = h;
                let out = d.borrow_mut().decode(&r.header, &r.slice);
                let in_bounds = (1..=640).contains(&w) && (1..=480).contains(&h);
                if in_bounds {
                    // Legal size: the data for it is then missing from the slice, or it fits.
                    prop_assert!(
                        matches!(
                            out,
                            Ok(_) | Err(Refusal::Validation(ValidationError::OutOfBounds { .. }))
                        ),
                        "{out:?}"
                    );
                } else {
                    prop_assert_eq!(
                        out,
                        Err(Refusal::Validation(ValidationError::ViewSize {
                            index: v,
                            width: w,
                            height: h
                        }))
                    );
                }
                Ok(())
            },
        )
        .unwrap();
}

#[test]
fn truncated_or_inconsistent_slices_are_refused() {
    let d = RefCell::new(Decoder::pull_cube_tool());
    runner(15_000)
        .run(
            &(
                valid_request(3),
                0u8..5,
                any::<u32>(),
                any::<prop::sample::Index>(),
            ),
            |(mut r, what, x, at)| {
                let len = r.slice.len();
                let part = match what {
                    0 => {
                        r.slice.truncate(at.index(len)); // any cut loses proprio bytes at least
                        None
                    }
                    1 => {
                        r.header.views[0].image_offset = (len as u32).saturating_sub(2).max(x);
                        Some("image")
                    }
                    2 => {
                        r.header.views[0].seg_offset = (len as u32).max(x).min(NO_SEGMENTATION - 1);
                        Some("segmentation")
                    }
                    3 => {
                        r.header.proprio_offset = (len as u32 - 35).max(x);
                        Some("proprio")
                    }
                    _ => {
                        r.header.task_kind = 2;
                        r.header.task_len = 1 + x % 4096;
                        r.header.task_offset =
                            len as u32 - r.header.task_len.min(len as u32) + 1 + x % 7;
                        Some("task")
                    }
                };
                let out = d.borrow_mut().decode(&r.header, &r.slice);
                match out {
                    Err(Refusal::Validation(ValidationError::OutOfBounds {
                        part: got, ..
                    })) => {
                        if let Some(want) = part {
                            prop_assert_eq!(got, want);
                        }
                    }
                    other => {
                        prop_assert!(false, "expected an out-of-bounds refusal, got {:?}", other)
                    }
                }
                Ok(())
            },
        )
        .unwrap();
}

#[test]
fn missing_masks_are_refused() {
    let d = RefCell::new(Decoder::pull_cube_tool());
    runner(5_000)
        .run(&valid_request(3), |mut r| {
            r.header.views[0].seg_offset = NO_SEGMENTATION;
            prop_assert_eq!(
                d.borrow_mut().decode(&r.header, &r.slice),
                Err(Refusal::MasksRequired(0))
            );
            Ok(())
        })
        .unwrap();
}

/// Raw bytes: a valid request's wire image with random bytes overwritten, or pure noise.
fn wire_bytes() -> impl Strategy<Value = Vec<u8>> {
    let mutated = (
        valid_request(6),
        proptest::collection::vec((any::<prop::sample::Index>(), any::<u8>()), 1..24),
    )
        .prop_map(|(r, edits)| {
            let mut bytes = header_bytes(&r.header);
            bytes.extend_from_slice(&r.slice);
            let n = bytes.len();
            for (i, b) in edits {
                // Aim most edits at the header, where the offsets and sizes are.
                let at = if i.index(4) == 0 {
                    i.index(n)
                } else {
                    i.index(HEADER_LEN)
                };
                bytes[at] = b;
            }
            bytes
        });
    prop_oneof![4 => mutated, 1 => proptest::collection::vec(any::<u8>(), 0..1024)]
}

fn header_bytes(h: &RequestHeader) -> Vec<u8> {
    let mut b = Vec::with_capacity(HEADER_LEN);
    for v in [h.protocol_version, h.kind, h.flags, h.num_views] {
        b.extend_from_slice(&v.to_le_bytes());
    }
    for v in [
        h.session_id,
        h.episode_id,
        h.step_index,
        h.listener_id[0],
        h.listener_id[1],
        h.seed,
    ] {
        b.extend_from_slice(&v.to_le_bytes());
    }
    for v in [
        h.proprio_offset,
        h.proprio_len,
        h.task_kind,
        h.task_offset,
        h.task_len,
        h.override_chunk,
        h.override_period,
    ] {
        b.extend_from_slice(&v.to_le_bytes());
    }
    b.extend_from_slice(&h.override_decay.to_le_bytes());
    for v in &h.views {
        for x in [
            v.role,
            v.width,
            v.height,
            v.image_offset,
            v.seg_offset,
            v.reserved,
        ] {
            b.extend_from_slice(&x.to_le_bytes());
        }
    }
    b.extend_from_slice(&h.model);
    assert_eq!(b.len(), HEADER_LEN);
    b
}

#[test]
fn arbitrary_wire_bytes_never_panic() {
    let d = RefCell::new(Decoder::pull_cube_tool());
    let (accepted, refused) = (Cell::new(0u32), Cell::new(0u32));
    runner(25_000)
        .run(&wire_bytes(), |bytes| {
            let (header, slice) = header_from_bytes(&bytes);
            match d.borrow_mut().decode(&header, slice) {
                Ok(_) => accepted.set(accepted.get() + 1),
                Err(e) => {
                    prop_assert_ne!(e.status(), Status::Ok);
                    refused.set(refused.get() + 1);
                }
            }
            Ok(())
        })
        .unwrap();
    let (accepted, refused) = (accepted.get(), refused.get());
    assert!(
        accepted > 0 && refused > 0,
        "the generator must reach both outcomes: {accepted} accepted, {refused} refused"
    );
}

/// A `Server<NoopEngine>` with the test checkpoint's shape and sampler, in a thread.
struct InProcessService {
    stop: std::sync::Arc<std::sync::atomic::AtomicBool>,
    thread: Option<std::thread::JoinHandle<()>>,
}

impl InProcessService {
    fn start(domain: &str, name: &str) -> Self {
        let mut spec = NoopEngine::default_spec();
        spec.sampling = Some(SamplingConfig::pull_cube_tool());
        spec.points_per_view = 32;
        spec.track_len = 8;
        let config = ServiceConfig {
            name: name.to_owned(),
            domain: Some(domain.to_owned()),
            wait_mode: WaitMode::Blocking,
            warmup_runs: 0,
            ..ServiceConfig::default()
        };
        let (tx, rx) = std::sync::mpsc::channel();
        let thread = std::thread::spawn(move || {
            let mut server = Server::new(config, NoopEngine::new(spec)).expect("server");
            tx.send(server.stop_flag()).expect("send stop flag");
            server.serve().expect("serve");
        });
        let stop = rx
            .recv_timeout(Duration::from_secs(30))
            .expect("server started");
        Self {
            stop,
            thread: Some(thread),
        }
    }
}

impl Drop for InProcessService {
    fn drop(&mut self) {
        self.stop.store(true, Ordering::Relaxed);
        if let Some(t) = self.thread.take() {
            let _ = t.join();
        }
    }
}

/// What the service must answer, from the decoder's verdict and the session rules: every step
/// uses a fresh session id, so a step without the episode-start flag is for an unknown session.
fn expected_status(d: &mut Decoder, h: &RequestHeader, slice: &[u8]) -> Status {
    match d.decode(h, slice) {
        Err(e) => e.status(),
        Ok(Accepted::Control(_)) => Status::Ok,
        // The model check comes before the session lookup: the test checkpoint has no text
        // encoder, so a text task is refused whatever the session (found by a random case:
        // task_kind 2 with an empty text and no episode-start flag).
        Ok(Accepted::Step { .. }) if h.task_kind == TASK_TEXT => Status::InvalidInput,
        Ok(Accepted::Step { .. }) if h.flags & FLAG_EPISODE_START == 0 => Status::UnknownSession,
        // One model: an episode start may name none (bytes up to the first NUL, UTF-8).
        Ok(Accepted::Step { .. }) if h.model_name() != Some("") => Status::InvalidInput,
        Ok(Accepted::Step { .. }) => {
            let k = 8; // NoopEngine::default_spec()
            let chunk = if h.override_chunk == 0 {
                k
            } else {
                h.override_chunk
            };
            let period = if h.override_period == 0 {
                1
            } else {
                h.override_period
            };
            let decay_ok = h.flags & FLAG_OVERRIDE_DECAY == 0 || h.override_decay.abs() <= 10.0;
            if chunk <= k && period <= chunk && decay_ok {
                Status::Ok
            } else {
                Status::InvalidInput
            }
        }
    }
}

fn service_request() -> impl Strategy<Value = Request> {
    let steps = prop_oneof![
        valid_request(6),
        (valid_request(3), 0usize..9, non_finite()).prop_map(|(mut r, i, v)| {
            set_proprio(&mut r, i, v);
            r
        }),
        valid_request(3).prop_map(|mut r| {
            r.header.views[0].seg_offset = NO_SEGMENTATION;
            r
        }),
        // A model name, which a one-model service refuses at an episode start.
        (valid_request(2), prop_oneof![Just("m1"), Just("")]).prop_map(|(mut r, name)| {
            r.header.set_model_name(name);
            r
        }),
        wire_bytes().prop_map(|b| {
            let (header, slice) = header_from_bytes(&b);
            Request {
                header,
                slice: slice.to_vec(),
            }
        }),
    ];
    (
        steps,
        any::<bool>(),
        0u32..12,
        0u32..12,
        prop_oneof![Just(f32::NAN), -2.0f32..2.0, -60.0f32..60.0],
        any::<bool>(),
    )
        .prop_map(|(mut r, start, chunk, period, decay, override_decay)| {
            if start {
                r.header.flags |= FLAG_EPISODE_START;
            }
            if override_decay {
                r.header.flags |= FLAG_OVERRIDE_DECAY;
            }
            r.header.override_chunk = chunk;
            r.header.override_period = period;
            r.header.override_decay = decay;
            // Keep clear of open defect D1 (step indices near u64::MAX), tested on its own in
            // reliability_defects.rs.
            r.header.step_index &= (1 << 62) - 1;
            r
        })
}

#[test]
fn the_real_service_answers_every_generated_request_with_the_expected_status() {
    let domain = samtm_tests::unique_domain("fuzzsvc");
    let name = "fuzzsvc";
    let _service = InProcessService::start(&domain, name);
    let raw = reliability_support::RawClient::connect(&domain, name);
    let d = RefCell::new(Decoder::pull_cube_tool());
    let statuses = RefCell::new([0u32; 7]);
    let next_session = Cell::new(1u64);
    let roundtrip = |header: RequestHeader, slice: &[u8]| -> (u32, String) {
        raw.request(header, slice, Duration::from_secs(5))
            .unwrap_or_else(|| {
                panic!("no answer within 5 s: the service died or hung on {header:?}")
            })
    };
    let started = Instant::now();
    runner(20_000)
        .run(&service_request(), |mut r| {
            // Fresh session per case; the protocol fields under test stay as generated.
            r.header.session_id = next_session.get();
            next_session.set(next_session.get() + 1);
            let want = expected_status(&mut d.borrow_mut(), &r.header, &r.slice);
            let (status, message) = roundtrip(r.header, &r.slice);
            let got = Status::from_u32(status);
            prop_assert!(got.is_some(), "untyped status {}", status);
            prop_assert_eq!(got, Some(want), "message {:?}", message);
            if want != Status::Ok {
                prop_assert!(!message.is_empty(), "refusal without a message");
            }
            statuses.borrow_mut()[want as usize] += 1;
            if want == Status::Ok && r.header.kind == RequestKind::Step as u32 {
                let end = RequestHeader {
                    kind: RequestKind::EndSession as u32,
                    session_id: r.header.session_id,
                    ..RequestHeader::default()
                };
                prop_assert_eq!(roundtrip(end, &[]).0, Status::Ok as u32);
            }
            Ok(())
        })
        .unwrap();
    let statuses = statuses.into_inner();
    eprintln!("service cases by status (Ok, Version, Invalid, Unknown, Masks, Rejected, Internal): {statuses:?} in {:?}", started.elapsed());
    for s in [
        Status::Ok,
        Status::VersionMismatch,
        Status::InvalidInput,
        Status::UnknownSession,
        Status::MasksRequired,
    ] {
        assert!(
            statuses[s as usize] > 0,
            "the generator never reached {s:?}"
        );
    }
    let health = RequestHeader {
        kind: RequestKind::Health as u32,
        ..RequestHeader::default()
    };
    assert_eq!(roundtrip(health, &[]).0, Status::Ok as u32);
}
