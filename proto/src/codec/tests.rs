use std::path::PathBuf;

use proptest::prelude::*;

use super::*;
use crate::bounds::BoxBounds;
use crate::episode::{ActionMode, EpisodeOutcome, EpisodeResult};
use crate::features::FeatureMap;
use crate::policy::{ConditionalGmmSnapshot, GaussianSnapshot, GmrComponent, LinearGaussianSnapshot};
use crate::wire::*;

// ---------------------------------------------------------------- examples

const CHOL2: [f64; 4] = [1.0, 0.0, 0.5, 2.0];

fn linear_gaussian() -> PolicySnapshot {
    PolicySnapshot::LinearGaussian(LinearGaussianSnapshot {
        context_dim: 2,
        action_dim: 2,
        features: FeatureMap::Linear,
        gain: vec![0.5, -1.0, 0.25, 2.0, 0.0, -0.75],
        chol: CHOL2.to_vec(),
    })
}

fn rbf_gaussian() -> PolicySnapshot {
    PolicySnapshot::LinearGaussian(LinearGaussianSnapshot {
        context_dim: 2,
        action_dim: 2,
        features: FeatureMap::Rbf { dim: 2, centres: vec![0.0, 0.0, 1.0, -1.0], widths: vec![0.5, 0.25] },
        gain: vec![1.0, 2.0, 3.0, -1.0, -2.0, -3.0],
        chol: CHOL2.to_vec(),
    })
}

fn mixture() -> PolicySnapshot {
    PolicySnapshot::ConditionalGmm(ConditionalGmmSnapshot {
        context_dim: 2,
        action_dim: 2,
        components: vec![GmrComponent {
            log_norm: -1.5,
            context_mean: vec![0.25, -0.25],
            context_whitener: vec![2.0, 0.0, -0.5, 4.0],
            regression: vec![1.0, 0.0, 0.0, 1.0],
            offset: vec![0.125, -0.125],
            chol: CHOL2.to_vec(),
        }],
    })
}

fn gaussian() -> PolicySnapshot {
    PolicySnapshot::Gaussian(GaussianSnapshot { mean: vec![0.25, -0.5], chol: CHOL2.to_vec() })
}

fn hello() -> Hello {
    Hello {
        protocol_version: version::PROTOCOL_VERSION,
        worker_name: "rig-7".into(),
        host: "lab-pc-2".into(),
        task_id: "reaching".into(),
        context_dim: 2,
        action_dim: 25,
        capacity: 8,
        hardware: true,
        context_box: BoxBounds::new(vec![0.0, -3.0], vec![3.0, 3.0]).unwrap(),
        action_bounds: Some(BoxBounds::new(vec![-0.5; 25], vec![0.5; 25]).unwrap()),
        episode_ms: 4000,
        facts: vec![("robot".into(), "rig-7 arm".into()), ("firmware".into(), "2.1.0".into())],
    }
}

fn lease() -> Lease {
    Lease {
        lease_id: LeaseId(42),
        run_id: "run-3".into(),
        seed: 0xdead_beef_cafe,
        trial: 1,
        iteration: 17,
        policies: vec![
            LeasePolicy::Published(PolicyId {
                trial: 1,
                iteration: 17,
                index: 0,
                publication: 0x0b0e_5eed_0000_0003,
            }),
            LeasePolicy::Inline(gaussian()),
        ],
        episodes: vec![
            LeasedEpisode { episode: 300, context: vec![0.5, -0.25], policy: 0, mode: ActionMode::Sample },
            LeasedEpisode { episode: 301, context: vec![-1.0, 1.0], policy: 1, mode: ActionMode::Mean },
        ],
        deadline_ms: 30_000,
    }
}

fn results() -> Results {
    let ok = |episode, reward| EpisodeResult {
        trial: 1,
        iteration: 17,
        episode,
        action: vec![0.5, 1.5],
        outcome: Ok(EpisodeOutcome { reward, diagnostics: vec![0.25] }),
    };
    let failed = |episode, failure| EpisodeResult {
        trial: 1,
        iteration: 17,
        episode,
        action: vec![],
        outcome: Err(failure),
    };
    Results {
        worker_id: WorkerId(3),
        lease_id: LeaseId(42),
        learner_token: 0x005e_ed0f_1ea7,
        results: vec![
            ok(300, -2.5),
            ok(301, -0.125),
            failed(302, EpisodeFailure::UnknownPolicy(9)),
            failed(303, EpisodeFailure::Sampling("singular".into())),
            failed(304, EpisodeFailure::Environment("timeout".into())),
            EpisodeResult {
                trial: 1,
                iteration: 17,
                episode: 305,
                action: vec![0.5, 1.5],
                outcome: Err(EpisodeFailure::NonFinite("reward is NaN".into())),
            },
        ],
    }
}

/// One fully populated example per message kind.
fn examples() -> Vec<Message> {
    vec![
        Message::Hello(hello()),
        Message::Welcome(Welcome {
            run_id: "run-3".into(),
            worker_id: WorkerId(3),
            accepted_capacity: 4,
            learner_token: 0x005e_ed0f_1ea7,
        }),
        Message::Refusal(Refusal {
            run_id: "run-3".into(),
            reasons: vec![
                RefusalReason::ProtocolVersion { expected: 1, actual: 2 },
                RefusalReason::TaskId { expected: "reaching".into(), actual: "toy".into() },
                RefusalReason::ContextDim { expected: 2, actual: 1 },
                RefusalReason::ActionDim { expected: 25, actual: 3 },
                RefusalReason::ContextBox {
                    expected: "[0, 3] × [-3, 3]".into(),
                    actual: "[0, 2] × [-3, 3]".into(),
                },
                RefusalReason::ActionBounds { expected: "none".into(), actual: "[-1, 1]".into() },
                RefusalReason::Other("hardware workers are not allowed in this run".into()),
            ],
        }),
        Message::WorkRequest(WorkRequest {
            worker_id: WorkerId(3),
            max_episodes: 6,
            learner_token: 0x005e_ed0f_1ea7,
        }),
        Message::Lease(lease()),
        Message::PolicyUpdate(PolicyUpdate {
            run_id: "run-3".into(),
            trial: 1,
            iteration: 17,
            publication: 0x0b0e_5eed_0000_0003,
            snapshots: vec![linear_gaussian(), rbf_gaussian(), mixture(), gaussian()],
        }),
        Message::Results(results()),
        Message::Heartbeat(Heartbeat {
            worker_id: WorkerId(3),
            sequence: 1234,
            learner_token: 0x005e_ed0f_1ea7,
            paused: Some("needs the operator: reset the ball".into()),
        }),
        Message::Shutdown(Shutdown { reason: ShutdownReason::Quarantined("3 malformed results".into()) }),
        Message::PolicyRequest(PolicyRequest {
            worker_id: WorkerId(3),
            learner_token: 0x005e_ed0f_1ea7,
            trial: 1,
            iteration: 17,
            publication: 0x0b0e_5eed_0000_0003,
        }),
    ]
}

const KINDS: [&str; 10] = [
    "hello",
    "welcome",
    "refusal",
    "work_request",
    "lease",
    "policy_update",
    "results",
    "heartbeat",
    "shutdown",
    "policy_request",
];

fn example(kind: &str) -> Message {
    examples().into_iter().find(|m| m.kind() == kind).unwrap()
}

fn payload_of(frame: &[u8]) -> &[u8] {
    &frame[HEADER_LEN..]
}

fn frame_with_payload(payload: &[u8]) -> Vec<u8> {
    let mut f = MAGIC.to_vec();
    f.extend_from_slice(&version::PROTOCOL_VERSION.to_le_bytes());
    f.extend_from_slice(&(payload.len() as u32).to_le_bytes());
    f.extend_from_slice(payload);
    f
}

// ---------------------------------------------------------------- fixtures

fn fixtures_dir() -> PathBuf {
    PathBuf::from(env!("CARGO_MANIFEST_DIR")).join("tests").join("fixtures")
}

fn to_hex(bytes: &[u8]) -> String {
    let mut s = String::new();
    for line in bytes.chunks(32) {
        for b in line {
            s.push_str(&format!("{b:02x}"));
        }
        s.push('\n');
    }
    s
}

fn from_hex(text: &str) -> Vec<u8> {
    let digits: Vec<u8> = text
        .lines()
        .filter(|l| !l.starts_with('#'))
        .flat_map(|l| l.bytes().filter(|b| !b.is_ascii_whitespace()))
        .collect();
    assert!(digits.len().is_multiple_of(2), "odd number of hex digits");
    digits
        .chunks(2)
        .map(|p| u8::from_str_radix(std::str::from_utf8(p).unwrap(), 16).expect("a hex digit"))
        .collect()
}

fn fixture_text(msg: &Message) -> String {
    format!(
        "# {} message, a fixed example; frame produced by curio-proto's codec at protocol version {} \
         (regenerate with CURIO_BLESS=1)\n{}",
        msg.kind(),
        version::PROTOCOL_VERSION,
        to_hex(&encode(msg))
    )
}

/// Compares the example of `kind` with its committed fixture, or rewrites the
/// fixture when `CURIO_BLESS=1`.
fn check_fixture(kind: &str) {
    let msg = example(kind);
    let path = fixtures_dir().join(format!("{kind}.hex"));
    let expected = fixture_text(&msg);
    if std::env::var_os("CURIO_BLESS").is_some_and(|v| v == "1") {
        std::fs::create_dir_all(fixtures_dir()).unwrap();
        std::fs::write(&path, &expected).unwrap();
        return;
    }
    let committed = std::fs::read_to_string(&path)
        .unwrap_or_else(|e| panic!("cannot read {}: {e}; create it with CURIO_BLESS=1", path.display()));
    assert!(
        committed == expected,
        "the {kind} frame differs from {}:\ncommitted:\n{committed}\nnow:\n{expected}\n\
         if the wire format changed on purpose, bump PROTOCOL_VERSION as needed and rerun with CURIO_BLESS=1",
        path.display()
    );
    // The committed bytes decode to the example.
    let bytes = from_hex(&committed);
    assert_eq!(decode(&bytes), Ok((msg, bytes.len())));
}

macro_rules! fixture_tests {
    ($($name:ident => $kind:literal),* $(,)?) => {
        $(#[test] fn $name() { check_fixture($kind); })*
    };
}

fixture_tests! {
    fixture_hello => "hello",
    fixture_welcome => "welcome",
    fixture_refusal => "refusal",
    fixture_work_request => "work_request",
    fixture_lease => "lease",
    fixture_policy_update => "policy_update",
    fixture_policy_request => "policy_request",
    fixture_results => "results",
    fixture_heartbeat => "heartbeat",
    fixture_shutdown => "shutdown",
}

#[test]
fn one_example_and_one_fixture_per_kind() {
    let kinds: Vec<&str> = examples().iter().map(Message::kind).collect();
    assert_eq!(kinds, KINDS);
    if std::env::var_os("CURIO_BLESS").is_some() {
        return;
    }
    let mut files: Vec<String> = std::fs::read_dir(fixtures_dir())
        .unwrap()
        .map(|e| e.unwrap().file_name().into_string().unwrap())
        .filter(|n| n.ends_with(".hex"))
        .collect();
    files.sort();
    let mut want: Vec<String> = KINDS.iter().map(|k| format!("{k}.hex")).collect();
    want.sort();
    assert_eq!(files, want, "stale or missing fixtures");
}

#[test]
fn examples_are_valid() {
    for m in examples() {
        assert_eq!(validate(&m), Ok(()), "{}", m.kind());
    }
}

// ---------------------------------------------------------------- framing

#[test]
fn header_layout() {
    let f = encode(&example("heartbeat"));
    assert_eq!(f[..4], *b"CRIO");
    assert_eq!(f[4..8], version::PROTOCOL_VERSION.to_le_bytes());
    assert_eq!(u32::from_le_bytes(f[8..12].try_into().unwrap()) as usize, f.len() - HEADER_LEN);
}

#[test]
fn header_claiming_2_pow_31_bytes_is_too_large() {
    for len in [1u32 << 31, u32::MAX, MAX_PAYLOAD as u32 + 1] {
        let mut h = MAGIC.to_vec();
        h.extend_from_slice(&version::PROTOCOL_VERSION.to_le_bytes());
        h.extend_from_slice(&len.to_le_bytes());
        assert_eq!(decode(&h), Err(DecodeError::TooLarge { len: len as usize, max: MAX_PAYLOAD }));
    }
    // The limit itself is accepted and then waits for the payload.
    let mut h = MAGIC.to_vec();
    h.extend_from_slice(&version::PROTOCOL_VERSION.to_le_bytes());
    h.extend_from_slice(&(MAX_PAYLOAD as u32).to_le_bytes());
    assert_eq!(decode(&h), Err(DecodeError::Incomplete { needed: MAX_PAYLOAD }));
}

#[test]
fn forged_string_length_prefix_is_caught_by_the_limit() {
    // Check the layout the forgery relies on: variant 0 (Hello), the
    // protocol version, then the worker name's length prefix and bytes.
    let mut h = hello();
    h.worker_name = "w".into();
    let honest = encode(&Message::Hello(h));
    let v = version::PROTOCOL_VERSION as u8;
    assert_eq!(payload_of(&honest)[..4], [0, v, 1, b'w']);
    // A name of 2^40 bytes: varint marker 253 then a little-endian u64.
    let mut payload = vec![0, v, 253];
    payload.extend_from_slice(&(1u64 << 40).to_le_bytes());
    payload.extend_from_slice(b"www");
    match decode(&frame_with_payload(&payload)) {
        Err(DecodeError::Malformed(m)) => assert!(m.contains("limit"), "{m}"),
        other => panic!("expected the byte limit to reject the forged length, got {other:?}"),
    }
}

#[test]
fn forged_vector_length_prefix_is_an_error() {
    // Variant 6 (Results), worker 3, lease 42, the learner token (marker
    // 253 and a little-endian u64), then the results' length.
    let honest = encode(&Message::Results(results()));
    let mut head = vec![6, 3, 42, 253];
    head.extend_from_slice(&0x005e_ed0f_1ea7u64.to_le_bytes());
    assert_eq!(payload_of(&honest)[..head.len() + 1], [&head[..], &[6]].concat()[..]);
    let mut payload = head.clone();
    payload.push(253);
    payload.extend_from_slice(&(1u64 << 40).to_le_bytes());
    payload.extend_from_slice(&payload_of(&honest)[head.len() + 1..]);
    assert!(matches!(decode(&frame_with_payload(&payload)), Err(DecodeError::Malformed(_))));
}

#[test]
fn magic_and_version_are_checked_as_soon_as_they_arrive() {
    assert_eq!(decode(b"G"), Err(DecodeError::BadMagic { found: b"G".to_vec() }));
    assert_eq!(decode(b"GET / HTTP/1.1\r\n"), Err(DecodeError::BadMagic { found: b"GET ".to_vec() }));
    assert_eq!(decode(b""), Err(DecodeError::Incomplete { needed: HEADER_LEN }));
    assert_eq!(decode(b"CR"), Err(DecodeError::Incomplete { needed: HEADER_LEN - 2 }));
    for v in [0, version::PROTOCOL_VERSION + 1, u32::MAX] {
        let mut f = MAGIC.to_vec();
        f.extend_from_slice(&v.to_le_bytes());
        let want = DecodeError::UnsupportedVersion {
            found: v,
            supported: version::MIN_SUPPORTED..=version::PROTOCOL_VERSION,
        };
        assert_eq!(decode(&f), Err(want.clone()));
        f.extend_from_slice(&[0; 4]);
        assert_eq!(decode(&f), Err(want));
    }
}

#[test]
fn trailing_bytes_inside_the_payload_are_malformed() {
    let f = encode(&example("heartbeat"));
    let mut payload = payload_of(&f).to_vec();
    payload.push(0);
    match decode(&frame_with_payload(&payload)) {
        Err(DecodeError::Malformed(m)) => assert!(m.contains("1 trailing bytes"), "{m}"),
        other => panic!("expected trailing bytes to be rejected, got {other:?}"),
    }
}

#[test]
fn decode_takes_one_frame_at_a_time() {
    let (a, b) = (example("heartbeat"), example("lease"));
    let mut buf = encode(&a);
    let first = buf.len();
    buf.extend_from_slice(&encode(&b));
    let (m, n) = decode(&buf).unwrap();
    assert_eq!((m, n), (a, first));
    let (m, n) = decode(&buf[first..]).unwrap();
    assert_eq!((m, n), (b, buf.len() - first));
}

#[test]
fn encode_refuses_a_payload_above_the_limit() {
    let big = Message::PolicyUpdate(PolicyUpdate {
        run_id: "r".into(),
        trial: 0,
        iteration: 0,
        publication: 0,
        snapshots: vec![PolicySnapshot::Gaussian(GaussianSnapshot {
            mean: vec![0.0; MAX_PAYLOAD / 8 + 1],
            chol: vec![],
        })],
    });
    assert!(matches!(try_encode(&big), Err(EncodeError::TooLarge { max: MAX_PAYLOAD, .. })));
}

// ---------------------------------------------------------------- validate

#[test]
fn validate_rejects_nan_rewards_that_the_codec_carries() {
    let mut r = results();
    let nan = f64::from_bits(0x7ff8_0000_0000_0abc);
    r.results[1].outcome = Ok(EpisodeOutcome { reward: nan, diagnostics: vec![] });
    let msg = Message::Results(r);
    // The codec carries the bits; validation is what rejects them.
    let (back, _) = decode(&encode(&msg)).unwrap();
    let Message::Results(back) = &back else { panic!("kind changed") };
    assert_eq!(back.results[1].outcome.as_ref().unwrap().reward.to_bits(), nan.to_bits());
    let e = validate(&msg).unwrap_err();
    assert_eq!(e, ValidationError::NonFinite { field: "reward", item: 1 });
    assert_eq!(e.to_string(), "reward of entry 1 is not a finite number");

    let mut r = results();
    r.results[0].action[1] = f64::INFINITY;
    assert_eq!(validate(&Message::Results(r)), Err(ValidationError::NonFinite { field: "action", item: 0 }));
    let mut r = results();
    r.results[1].action.push(0.0);
    assert_eq!(
        validate(&Message::Results(r)),
        Err(ValidationError::Length { field: "action", item: 1, expected: 2, got: 3 })
    );
}

#[test]
fn validate_rejects_wrong_length_contexts() {
    let mut l = lease();
    l.episodes[1].context.push(0.0);
    let e = validate(&Message::Lease(l)).unwrap_err();
    assert_eq!(e, ValidationError::Length { field: "context", item: 1, expected: 2, got: 3 });
    assert!(e.to_string().contains("context of entry 1 has 3 entries, expected 2"), "{e}");

    // Consistent contexts that do not fit the inline snapshot's dimension.
    let mut l = lease();
    l.policies[1] = LeasePolicy::Inline(linear_gaussian());
    for ep in &mut l.episodes {
        ep.context = vec![0.0; 3];
    }
    assert!(matches!(
        validate(&Message::Lease(l)),
        Err(ValidationError::Snapshot { item: 1, cause: SnapshotError::Dims { .. } })
    ));

    let mut l = lease();
    l.episodes[0].context[0] = f64::NAN;
    assert_eq!(validate(&Message::Lease(l)), Err(ValidationError::NonFinite { field: "context", item: 0 }));
}

#[test]
fn validate_rejects_malformed_snapshots() {
    let Message::PolicyUpdate(mut u) = example("policy_update") else { unreachable!() };
    let PolicySnapshot::ConditionalGmm(g) = &mut u.snapshots[2] else { unreachable!() };
    g.components[0].chol[1] = 0.5;
    let e = validate(&Message::PolicyUpdate(u)).unwrap_err();
    assert_eq!(e, ValidationError::Snapshot { item: 2, cause: SnapshotError::NotCholesky("chol") });
    assert!(e.to_string().contains("policy snapshot 2 is invalid"), "{e}");

    // Forged dimensions are bounded before the snapshot's shape arithmetic.
    let mut l = lease();
    l.policies[1] = LeasePolicy::Inline(PolicySnapshot::LinearGaussian(LinearGaussianSnapshot {
        context_dim: 2,
        action_dim: usize::MAX / 2,
        features: FeatureMap::Linear,
        gain: vec![],
        chol: vec![],
    }));
    assert!(matches!(
        validate(&Message::Lease(l)),
        Err(ValidationError::OutOfRange { field: "policy action dimension", .. })
    ));

    // Snapshots of one update agree on the action dimension.
    let Message::PolicyUpdate(mut u) = example("policy_update") else { unreachable!() };
    u.snapshots.push(PolicySnapshot::Gaussian(GaussianSnapshot { mean: vec![0.0], chol: vec![1.0] }));
    assert!(matches!(
        validate(&Message::PolicyUpdate(u)),
        Err(ValidationError::Length { field: "policy action dimension", item: 4, expected: 2, got: 1 })
    ));
}

#[test]
fn validate_rejects_bad_names() {
    let mut h = hello();
    h.worker_name = "x".repeat(MAX_NAME_LEN);
    assert_eq!(validate(&Message::Hello(h.clone())), Ok(()));
    h.worker_name.push('x');
    let e = validate(&Message::Hello(h)).unwrap_err();
    assert_eq!(e, ValidationError::TooLong { field: "worker name", len: 257, max: MAX_NAME_LEN });
    assert_eq!(e.to_string(), "worker name is 257 bytes long, at most 256 are accepted");

    let mut h = hello();
    h.task_id.clear();
    assert_eq!(validate(&Message::Hello(h)), Err(ValidationError::EmptyName { field: "task id" }));

    let mut h = hello();
    h.host.clear();
    assert_eq!(validate(&Message::Hello(h)), Err(ValidationError::EmptyName { field: "host" }));
    let mut h = hello();
    h.host = "h".repeat(MAX_NAME_LEN + 1);
    assert_eq!(
        validate(&Message::Hello(h)),
        Err(ValidationError::TooLong { field: "host", len: MAX_NAME_LEN + 1, max: MAX_NAME_LEN })
    );

    let mut l = lease();
    l.run_id = "é".repeat(129); // 258 bytes
    assert!(matches!(validate(&Message::Lease(l)), Err(ValidationError::TooLong { field: "run id", .. })));
}

#[test]
fn validate_rejects_bad_boxes_and_facts() {
    let mut h = hello();
    h.context_box = BoxBounds::new(vec![0.0], vec![1.0]).unwrap();
    assert_eq!(
        validate(&Message::Hello(h)),
        Err(ValidationError::Length { field: "context box", item: 0, expected: 2, got: 1 })
    );
    // A decoded box has not been through its constructor: forge one.
    let forged = |low: f64, high: f64| {
        let raw = bincode::serde::encode_to_vec((vec![low; 25], vec![high; 25]), bincode::config::standard())
            .unwrap();
        let (b, _): (BoxBounds, usize) =
            bincode::serde::decode_from_slice(&raw, bincode::config::standard()).unwrap();
        b
    };
    let mut h = hello();
    h.action_bounds = Some(forged(1.0, -1.0));
    assert_eq!(validate(&Message::Hello(h)), Err(ValidationError::EmptyBox { field: "action bounds" }));
    let mut h = hello();
    h.action_bounds = Some(forged(f64::NAN, 1.0));
    assert_eq!(
        validate(&Message::Hello(h)),
        Err(ValidationError::NonFinite { field: "action bounds", item: 0 })
    );
    let mut h = hello();
    h.facts = vec![("k".into(), "v".into()); MAX_FACTS + 1];
    assert!(matches!(validate(&Message::Hello(h)), Err(ValidationError::Count { field: "facts", .. })));
    let mut h = hello();
    h.facts = vec![(String::new(), "v".into())];
    assert_eq!(validate(&Message::Hello(h)), Err(ValidationError::EmptyName { field: "fact name" }));
    let m = Message::Heartbeat(Heartbeat {
        worker_id: WorkerId(1),
        sequence: 1,
        learner_token: 2,
        paused: Some("x".repeat(MAX_TEXT_LEN + 1)),
    });
    assert!(matches!(validate(&m), Err(ValidationError::TooLong { field: "pause reason", .. })));
}

#[test]
fn validate_rejects_unknown_policies_and_bad_counts() {
    let mut l = lease();
    l.episodes[1].policy = 5;
    assert_eq!(
        validate(&Message::Lease(l)),
        Err(ValidationError::UnknownPolicy { item: 1, policy: 5, n_policies: 2 })
    );
    let mut l = lease();
    l.episodes.clear();
    assert!(matches!(
        validate(&Message::Lease(l)),
        Err(ValidationError::Count { field: "lease episodes", .. })
    ));
    let mut h = hello();
    h.capacity = 0;
    assert!(matches!(
        validate(&Message::Hello(h)),
        Err(ValidationError::OutOfRange { field: "capacity", .. })
    ));
    let mut r = results();
    r.results.clear();
    assert!(matches!(validate(&Message::Results(r)), Err(ValidationError::Count { field: "results", .. })));
    let mut r = results();
    r.results[5].outcome = Err(EpisodeFailure::NonFinite("x".repeat(limits::MAX_TEXT_LEN + 1)));
    assert!(matches!(validate(&Message::Results(r)), Err(ValidationError::TooLong { .. })));
}

#[test]
fn a_busy_worker_may_ask_for_no_episodes() {
    // A worker whose threads hold its whole capacity says so with 0.
    let msg = Message::WorkRequest(WorkRequest { worker_id: WorkerId(3), max_episodes: 0, learner_token: 1 });
    assert_eq!(validate(&msg), Ok(()));
    let too_many = WorkRequest {
        worker_id: WorkerId(3),
        max_episodes: limits::MAX_EPISODES as u32 + 1,
        learner_token: 1,
    };
    assert!(matches!(
        validate(&Message::WorkRequest(too_many)),
        Err(ValidationError::OutOfRange { field: "max episodes", .. })
    ));
}

// ---------------------------------------------------------------- properties

fn num() -> impl Strategy<Value = f64> {
    -1e3..1e3f64
}

fn nums(n: usize) -> impl Strategy<Value = Vec<f64>> {
    prop::collection::vec(num(), n)
}

fn chol(d: usize) -> impl Strategy<Value = Vec<f64>> {
    nums(d * d).prop_map(move |mut m| {
        for i in 0..d {
            m[i * d + i] = m[i * d + i].abs() + 0.1;
            for j in i + 1..d {
                m[i * d + j] = 0.0;
            }
        }
        m
    })
}

fn name_s() -> impl Strategy<Value = String> {
    "[a-z0-9._-]{1,24}"
}

fn text_s() -> impl Strategy<Value = String> {
    "\\PC{0,40}"
}

fn features(ds: usize) -> impl Strategy<Value = FeatureMap> {
    prop_oneof![
        Just(FeatureMap::Linear),
        Just(FeatureMap::Quadratic),
        (1..4usize)
            .prop_flat_map(move |n| (nums(n * ds), prop::collection::vec(0.1..2.0f64, ds)))
            .prop_map(move |(centres, widths)| FeatureMap::Rbf { dim: ds, centres, widths }),
    ]
}

fn snapshot(ds: usize, da: usize) -> impl Strategy<Value = PolicySnapshot> {
    let lg = features(ds)
        .prop_flat_map(move |f| {
            let nf = f.n_features(ds);
            (Just(f), nums(da * nf), chol(da))
        })
        .prop_map(move |(features, gain, chol)| {
            PolicySnapshot::LinearGaussian(LinearGaussianSnapshot {
                context_dim: ds,
                action_dim: da,
                features,
                gain,
                chol,
            })
        });
    let component = (num(), nums(ds), chol(ds), nums(da * ds), nums(da), chol(da)).prop_map(
        |(log_norm, context_mean, context_whitener, regression, offset, chol)| GmrComponent {
            log_norm,
            context_mean,
            context_whitener,
            regression,
            offset,
            chol,
        },
    );
    let gmm = prop::collection::vec(component, 1..4).prop_map(move |components| {
        PolicySnapshot::ConditionalGmm(ConditionalGmmSnapshot { context_dim: ds, action_dim: da, components })
    });
    let gauss = (nums(da), chol(da))
        .prop_map(|(mean, chol)| PolicySnapshot::Gaussian(GaussianSnapshot { mean, chol }));
    prop_oneof![lg, gmm, gauss]
}

fn mode() -> impl Strategy<Value = ActionMode> {
    prop_oneof![Just(ActionMode::Sample), Just(ActionMode::Mean)]
}

fn lease_s(ds: usize, da: usize) -> impl Strategy<Value = Lease> {
    let policy = prop_oneof![
        snapshot(ds, da).prop_map(LeasePolicy::Inline),
        any::<(u32, u32, u32)>().prop_map(|(trial, iteration, index)| LeasePolicy::Published(PolicyId {
            publication: u64::from(index) * 3,
            trial,
            iteration,
            index
        })),
    ];
    (any::<u64>(), name_s(), any::<u64>(), any::<u32>(), any::<u32>(), prop::collection::vec(policy, 1..4))
        .prop_flat_map(move |(id, run_id, seed, trial, iteration, policies)| {
            let np = policies.len() as u32;
            let episode =
                (any::<u64>(), nums(ds), 0..np, mode()).prop_map(|(episode, context, policy, mode)| {
                    LeasedEpisode { episode, context, policy, mode }
                });
            (
                Just((id, run_id, seed, trial, iteration, policies)),
                prop::collection::vec(episode, 1..8),
                1..u64::MAX,
            )
        })
        .prop_map(|((id, run_id, seed, trial, iteration, policies), episodes, deadline_ms)| Lease {
            lease_id: LeaseId(id),
            run_id,
            seed,
            trial,
            iteration,
            policies,
            episodes,
            deadline_ms,
        })
}

fn result_s(da: usize) -> impl Strategy<Value = EpisodeResult> {
    let ok = (nums(da), num(), prop::collection::vec(num(), 0..4))
        .prop_map(|(a, reward, diagnostics)| (a, Ok(EpisodeOutcome { reward, diagnostics })));
    let failure = prop_oneof![
        any::<u32>().prop_map(EpisodeFailure::UnknownPolicy),
        text_s().prop_map(EpisodeFailure::Sampling),
        text_s().prop_map(EpisodeFailure::Environment),
        text_s().prop_map(EpisodeFailure::NonFinite),
    ];
    let failed = (prop_oneof![nums(da), Just(vec![])], failure).prop_map(|(a, f)| (a, Err(f)));
    (any::<(u32, u32, u64)>(), prop_oneof![ok, failed]).prop_map(
        |((trial, iteration, episode), (action, outcome))| EpisodeResult {
            trial,
            iteration,
            episode,
            action,
            outcome,
        },
    )
}

/// A valid box of dimension `dim`.
fn box_s(dim: usize) -> impl Strategy<Value = BoxBounds> {
    prop::collection::vec((-1e6..1e6f64, 0.0..1e6f64), dim).prop_map(|corners| {
        let low: Vec<f64> = corners.iter().map(|c| c.0).collect();
        let high = corners.iter().map(|c| c.0 + c.1).collect();
        BoxBounds::new(low, high).unwrap()
    })
}

fn reason() -> impl Strategy<Value = RefusalReason> {
    prop_oneof![
        any::<(u32, u32)>()
            .prop_map(|(expected, actual)| RefusalReason::ProtocolVersion { expected, actual }),
        (name_s(), name_s()).prop_map(|(expected, actual)| RefusalReason::TaskId { expected, actual }),
        any::<(u32, u32)>().prop_map(|(expected, actual)| RefusalReason::ContextDim { expected, actual }),
        any::<(u32, u32)>().prop_map(|(expected, actual)| RefusalReason::ActionDim { expected, actual }),
        (text_s(), text_s()).prop_map(|(expected, actual)| RefusalReason::ContextBox { expected, actual }),
        (text_s(), text_s()).prop_map(|(expected, actual)| RefusalReason::ActionBounds { expected, actual }),
        text_s().prop_map(RefusalReason::Other),
    ]
}

fn shutdown_reason() -> impl Strategy<Value = ShutdownReason> {
    prop_oneof![
        Just(ShutdownReason::RunFinished),
        Just(ShutdownReason::LearnerStopping),
        text_s().prop_map(ShutdownReason::Quarantined),
        Just(ShutdownReason::WorkerLeaving),
    ]
}

/// Random, valid messages of every kind.
fn message() -> impl Strategy<Value = Message> {
    (1..4usize, 1..4usize).prop_flat_map(|(ds, da)| {
        let cap = 1..=MAX_EPISODES as u32;
        prop_oneof![
            (
                (any::<u32>(), name_s(), name_s(), name_s(), cap.clone(), any::<bool>()),
                (
                    box_s(ds),
                    prop::option::of(box_s(da)),
                    any::<u64>(),
                    prop::collection::vec((name_s(), name_s()), 0..3)
                )
            )
                .prop_map(
                    move |(
                        (protocol_version, worker_name, host, task_id, capacity, hardware),
                        (context_box, action_bounds, episode_ms, facts),
                    )| {
                        Message::Hello(Hello {
                            protocol_version,
                            worker_name,
                            host,
                            task_id,
                            context_dim: ds as u32,
                            action_dim: da as u32,
                            capacity,
                            hardware,
                            context_box,
                            action_bounds,
                            episode_ms,
                            facts,
                        })
                    }
                ),
            (name_s(), any::<u64>(), cap.clone()).prop_map(|(run_id, w, accepted_capacity)| {
                Message::Welcome(Welcome {
                    run_id,
                    worker_id: WorkerId(w),
                    accepted_capacity,
                    learner_token: w ^ 7,
                })
            }),
            (name_s(), prop::collection::vec(reason(), 1..4))
                .prop_map(|(run_id, reasons)| Message::Refusal(Refusal { run_id, reasons })),
            (any::<u64>(), cap).prop_map(|(w, max_episodes)| Message::WorkRequest(WorkRequest {
                worker_id: WorkerId(w),
                max_episodes,
                learner_token: w ^ 7,
            })),
            lease_s(ds, da).prop_map(Message::Lease),
            (name_s(), any::<u32>(), any::<u32>(), prop::collection::vec(snapshot(ds, da), 1..4)).prop_map(
                |(run_id, trial, iteration, snapshots)| Message::PolicyUpdate(PolicyUpdate {
                    run_id,
                    trial,
                    iteration,
                    publication: u64::from(trial) << 32 | u64::from(iteration),
                    snapshots
                })
            ),
            (any::<u64>(), any::<u64>(), prop::collection::vec(result_s(da), 1..8)).prop_map(
                |(w, l, results)| {
                    Message::Results(Results {
                        worker_id: WorkerId(w),
                        lease_id: LeaseId(l),
                        learner_token: l ^ 7,
                        results,
                    })
                }
            ),
            (any::<(u64, u64)>(), prop::option::of(text_s())).prop_map(|((w, sequence), paused)| {
                Message::Heartbeat(Heartbeat {
                    worker_id: WorkerId(w),
                    sequence,
                    learner_token: w ^ 7,
                    paused,
                })
            }),
            shutdown_reason().prop_map(|reason| Message::Shutdown(Shutdown { reason })),
            any::<(u64, u32, u32)>().prop_map(|(w, trial, iteration)| {
                Message::PolicyRequest(PolicyRequest {
                    worker_id: WorkerId(w),
                    learner_token: w ^ 7,
                    trial,
                    iteration,
                    publication: w.rotate_left(17),
                })
            }),
        ]
    })
}

proptest! {
    #[test]
    fn round_trip(m in message()) {
        let bytes = encode(&m);
        let (back, used) = decode(&bytes).unwrap();
        prop_assert_eq!(used, bytes.len());
        prop_assert_eq!(encode(&back), bytes);
        prop_assert_eq!(back, m);
    }

    #[test]
    fn generated_messages_are_valid(m in message()) {
        prop_assert_eq!(validate(&m), Ok(()));
    }

    #[test]
    fn truncated_frames_are_incomplete(m in message(), frac in 0.0..1.0f64) {
        let bytes = encode(&m);
        let cut = ((bytes.len() as f64 * frac) as usize).min(bytes.len() - 1);
        let needed = if cut < HEADER_LEN { HEADER_LEN - cut } else { bytes.len() - cut };
        prop_assert_eq!(decode(&bytes[..cut]), Err(DecodeError::Incomplete { needed }));
    }

    #[test]
    fn frames_followed_by_more_bytes_take_only_their_own(
        m in message(),
        extra in prop::collection::vec(any::<u8>(), 0..64),
    ) {
        let mut bytes = encode(&m);
        let len = bytes.len();
        bytes.extend_from_slice(&extra);
        prop_assert_eq!(decode(&bytes), Ok((m, len)));
    }

    #[test]
    fn corrupted_frames_never_panic(m in message(), at in any::<prop::sample::Index>(), byte in any::<u8>()) {
        let mut bytes = encode(&m);
        let i = at.index(bytes.len());
        bytes[i] = byte;
        if let Ok((_, used)) = decode(&bytes) {
            prop_assert_eq!(used, bytes.len());
        }
    }
}

proptest! {
    #![proptest_config(ProptestConfig::with_cases(20_000))]

    #[test]
    fn random_bytes_are_rejected(bytes in prop::collection::vec(any::<u8>(), 0..512)) {
        let r = decode(&bytes);
        prop_assert!(r.is_err());
        if bytes.first().is_some_and(|&b| b != MAGIC[0]) {
            prop_assert!(matches!(r, Err(DecodeError::BadMagic { .. })), "{:?}", r);
        }
    }

    #[test]
    fn random_payloads_behind_a_valid_header_are_malformed_or_a_message(
        payload in prop::collection::vec(any::<u8>(), 0..512),
    ) {
        let frame = frame_with_payload(&payload);
        match decode(&frame) {
            Ok((_, used)) => prop_assert_eq!(used, frame.len()),
            Err(DecodeError::Malformed(_)) => {}
            Err(e) => prop_assert!(false, "unexpected {:?}", e),
        }
    }
}

#[test]
fn a_datagram_holds_exactly_one_valid_frame() {
    let msg = example("results");
    let frame = encode(&msg);
    assert_eq!(decode_datagram(&frame).unwrap(), msg);

    let mut two = frame.clone();
    two.extend_from_slice(&frame);
    assert_eq!(decode_datagram(&two), Err(DatagramError::Trailing { extra: frame.len() }));
    assert!(matches!(
        decode_datagram(&frame[..frame.len() - 1]),
        Err(DatagramError::Decode(DecodeError::Incomplete { .. }))
    ));
    assert!(matches!(decode_datagram(b"garbage!"), Err(DatagramError::Decode(DecodeError::BadMagic { .. }))));

    let Message::Results(mut bad) = msg else { unreachable!() };
    bad.results[0].outcome = Ok(crate::EpisodeOutcome { reward: f64::NAN, diagnostics: vec![] });
    assert!(matches!(decode_datagram(&encode(&Message::Results(bad))), Err(DatagramError::Invalid(_))));
}
