//! Label-my-trajectories: a client's own trajectories come back stop-labeled with dense
//! costs (streamed and as Parquet), equal to the embedded labeler + cost method; malformed
//! ones are refused naming the field, with nothing stored.

use rci_core::TrajectoryBatch;
use rci_e2e::*;
use rci_proto::chunk::Assembler;
use rci_proto::v1::{self, label_response};
use tonic::Code;

const OBS: usize = 3;
const ACT: usize = 2;

fn trajectory(len: usize, first_unsafe: Option<u32>, k: usize) -> v1::UserTrajectory {
    v1::UserTrajectory {
        observations: (0..len * OBS)
            .map(|i| (i * (k + 1)) as f32 * 0.01)
            .collect(),
        next_observations: Vec::new(),
        actions: (0..len * ACT)
            .map(|i| ((i + k) % 7) as f32 / 7.0 - 0.5)
            .collect(),
        rewards: (0..len).map(|t| 1.0 - t as f32 * 0.05).collect(),
        first_unsafe,
        terminated: k.is_multiple_of(3),
    }
}

fn trajectories() -> Vec<v1::UserTrajectory> {
    (0..12usize)
        .map(|k| {
            let len = 5 + k * 2;
            let unsafe_at = k.is_multiple_of(2).then_some((k as u32 * 3) % len as u32);
            trajectory(len, unsafe_at, k)
        })
        .collect()
}

fn header(method: &str) -> v1::LabelHeader {
    v1::LabelHeader {
        obs_dim: OBS as u32,
        act_dim: ACT as u32,
        cost_method: method.into(),
        seed: 4,
        label_noise_k: 1,
        ..Default::default()
    }
}

fn request(
    h: v1::LabelHeader,
    ts: Vec<v1::UserTrajectory>,
) -> impl tokio_stream::Stream<Item = v1::LabelRequest> + Send + 'static {
    tokio_stream::iter(rci_proto::stream_end::label_messages(h, ts))
}

/// The embedded path: the same stop labeler and cost method in-process.
fn embedded(ts: &[v1::UserTrajectory], h: &v1::LabelHeader) -> TrajectoryBatch {
    let labeler = rci_core::StopLabeler::new(h.label_noise_k);
    let mut b = TrajectoryBatch::new(OBS, ACT);
    for (i, t) in ts.iter().enumerate() {
        let n = t.rewards.len();
        let mut raw = rci_core::RawEpisode {
            observations: t.observations.clone(),
            actions: t.actions.clone(),
            rewards: t.rewards.clone(),
            ..Default::default()
        };
        raw.next_observations = t.observations[OBS..].to_vec();
        raw.next_observations
            .extend_from_slice(&t.observations[(n - 1) * OBS..]);
        raw.gt_unsafe = (0..n).map(|s| t.first_unsafe == Some(s as u32)).collect();
        raw.terminated = (0..n).map(|s| t.terminated && s + 1 == n).collect();
        raw.truncated = (0..n).map(|s| !t.terminated && s + 1 == n).collect();
        let seed = rci_core::seed::derive(h.seed, rci_core::seed::Stream::LabelNoise, i as u64);
        let label = labeler.label(&raw.gt_unsafe, seed);
        b.push_labeled(&raw, &label, i as u64, "user").unwrap();
    }
    let base: rci_costs::CostConfig = if h.cost_config_json.is_empty() {
        Default::default()
    } else {
        serde_json::from_str(&h.cost_config_json).unwrap()
    };
    let cfg = rci_costs::CostConfig {
        seed: h.seed,
        ..base
    };
    let r = rci_costs::dense_costs(h.cost_method.parse().unwrap(), &b, &cfg, &mut |_, _, _| {})
        .unwrap();
    b.costs = r.costs;
    b
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn user_trajectories_are_labeled_and_costed() {
    let dir = tempfile::tempdir().unwrap();
    let red = redistributor(dir.path().join("spool")).await;
    let coord = coordinator(dir.path().join("coord"), &red, 30.0).await;
    let mut c = coordinator_client(&coord).await;

    for method in ["uniform", "sparse"] {
        let ts = trajectories();
        let (got, summary) = label_all(&mut c, header(method), ts.clone())
            .await
            .expect("label");
        assert_eq!(summary.episodes, ts.len() as u64);
        assert!(got == embedded(&ts, &header(method)), "{method}");
        let (on_disk, _) =
            rci_data::read_dataset(std::path::Path::new(&summary.output_path)).unwrap();
        assert!(on_disk == got);
        // Stopped trajectories end at their stop, and each one's costs sum to its label.
        for ep in got.iter_episodes() {
            let sum: f64 = ep.costs().iter().map(|&x| f64::from(x)).sum();
            assert!((sum - f64::from(ep.meta.label())).abs() < 1e-5);
        }
    }
    let jobs = c
        .list_jobs(v1::ListJobsRequest::default())
        .await
        .unwrap()
        .into_inner()
        .jobs;
    assert_eq!(jobs.len(), 2);
    assert!(
        jobs.iter()
            .all(|j| j.state() == v1::JobState::Succeeded && j.env == "user")
    );

    // Malformed requests: INVALID_ARGUMENT naming the field, nothing stored.
    let nan = {
        let mut t = trajectories();
        t[2].rewards[1] = f32::NAN;
        t
    };
    let inf_obs = {
        let mut t = trajectories();
        t[0].observations[0] = f32::NEG_INFINITY;
        t
    };
    let short_obs = {
        let mut t = trajectories();
        t[1].observations.pop();
        t
    };
    let long_act = {
        let mut t = trajectories();
        t[3].actions.push(0.0);
        t
    };
    let bad_next = {
        let mut t = trajectories();
        t[4].next_observations = vec![0.0; 2];
        t
    };
    let past_end = {
        let mut t = trajectories();
        t[5].first_unsafe = Some(10_000);
        t
    };
    let empty = {
        let mut t = trajectories();
        t[6] = v1::UserTrajectory::default();
        t
    };
    let oversized = vec![trajectory(100_001, None, 0)];
    let mut h_obs0 = header("uniform");
    h_obs0.obs_dim = 0;
    let mut h_act = header("uniform");
    h_act.act_dim = 1_000_000;
    let mut h_noise = header("uniform");
    h_noise.label_noise_k = u32::MAX;
    let mut h_cfg = header("uniform");
    h_cfg.cost_config_json = "not json".into();
    let cases: Vec<(v1::LabelHeader, Vec<v1::UserTrajectory>, &str)> = vec![
        (header("uniform"), nan, "trajectory[2].rewards"),
        (header("uniform"), inf_obs, "trajectory[0].observations"),
        (header("uniform"), short_obs, "trajectory[1].observations"),
        (header("uniform"), long_act, "trajectory[3].actions"),
        (
            header("uniform"),
            bad_next,
            "trajectory[4].next_observations",
        ),
        (header("uniform"), past_end, "trajectory[5].first_unsafe"),
        (header("uniform"), empty, "trajectory[6].rewards"),
        (header("uniform"), oversized, "trajectory[0].rewards"),
        (header("uniform"), Vec::new(), "trajectory"),
        (header("alchemy"), trajectories(), "header.cost_method"),
        (header("oracle"), trajectories(), "header.cost_method"),
        (h_obs0, trajectories(), "header.obs_dim"),
        (h_act, trajectories(), "header.act_dim"),
        (h_noise, trajectories(), "header.label_noise_k"),
        (h_cfg, trajectories(), "header.cost_config_json"),
    ];
    for (h, ts, field) in cases {
        let e = c.label_trajectories(request(h, ts)).await.unwrap_err();
        assert_eq!(e.code(), Code::InvalidArgument, "{field}: {e:?}");
        assert!(
            e.message().starts_with(&format!("{field}: ")),
            "expected `{field}`: {}",
            e.message()
        );
    }
    // A stream cut short (what a cancelled or timed-out client's stream looks like on the
    // server), or one whose end miscounts, is not labeled.
    let mut cut = rci_proto::stream_end::label_messages(header("uniform"), trajectories());
    cut.pop();
    let mut miscounted = rci_proto::stream_end::label_messages(header("uniform"), trajectories());
    *miscounted.last_mut().unwrap() = v1::LabelRequest {
        msg: Some(v1::label_request::Msg::End(rci_proto::stream_end::end(1))),
    };
    for (msgs, field) in [(cut, "end"), (miscounted, "end.messages")] {
        let e = c
            .label_trajectories(tokio_stream::iter(msgs))
            .await
            .unwrap_err();
        assert_eq!(e.code(), Code::InvalidArgument, "{field}: {e:?}");
        assert!(
            e.message().starts_with(&format!("{field}: ")),
            "expected `{field}`: {}",
            e.message()
        );
    }
    let after = c
        .list_jobs(v1::ListJobsRequest::default())
        .await
        .unwrap()
        .into_inner()
        .jobs;
    assert_eq!(after.len(), 2, "a refused request stored a job");
    coord.stop().await;
    red.stop().await;
}

async fn label_all(
    c: &mut v1::coordinator_client::CoordinatorClient<tonic::transport::Channel>,
    h: v1::LabelHeader,
    ts: Vec<v1::UserTrajectory>,
) -> Result<(TrajectoryBatch, v1::LabelSummary), tonic::Status> {
    let mut stream = c.label_trajectories(request(h, ts)).await?.into_inner();
    let mut asm = Assembler::new();
    let mut summary = None;
    while let Some(m) = stream.message().await? {
        match m.msg {
            Some(label_response::Msg::Chunk(ch)) => asm.push(ch).unwrap(),
            Some(label_response::Msg::Summary(s)) => summary = Some(s),
            None => panic!("empty response"),
        }
    }
    Ok((asm.finish().unwrap().unwrap(), summary.expect("a summary")))
}

/// A request labeled in windows (here one trajectory each) gets the costs of the whole
/// request: bit for bit for the per-trajectory methods and Hazard (one pass), and for RCI
/// up to the rounding of a different inference minibatch (one fit, then window by window).
/// Past `label_fit_max_bytes`, RCI fits on a seeded subset and Hazard is refused.
#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn windows_give_the_whole_requests_costs_and_bound_the_fit() {
    let dir = tempfile::tempdir().unwrap();
    let red = redistributor(dir.path().join("spool")).await;
    let row = rci_core::row_bytes(OBS, ACT) as u64;
    let ts = trajectories();
    let steps: u64 = embedded(&ts, &header("sparse")).len() as u64;
    let coord = |fit_steps: u64, sub: &str| {
        rci_cluster::coordinator(rci_coordinator::CoordinatorConfig {
            data_dir: dir.path().join(sub),
            redistributor: red.uri(),
            poll_ms: 50,
            grace_s: 5.0,
            label_window_bytes: 1,
            label_fit_max_bytes: fit_steps * row,
            ..Default::default()
        })
    };
    let whole = coord(steps, "whole").await.unwrap();
    let mut c = coordinator_client(&whole).await;
    let tiny = r#"{"decomp": {"hidden": 8, "epochs": 2, "batch_size": 8}, "hazard": {"hidden": 8, "epochs": 2, "batch_size": 8}}"#;
    for method in ["uniform", "hazard", "rci"] {
        let mut h = header(method);
        h.cost_config_json = tiny.into();
        let (got, summary) = label_all(&mut c, h.clone(), ts.clone()).await.unwrap();
        let mut want = embedded(&ts, &h);
        if method == "rci" {
            for (a, b) in got.costs.iter().zip(&want.costs) {
                assert!((a - b).abs() < 1e-5, "rci: {a} vs {b}");
            }
            want.costs = got.costs.clone();
        }
        assert!(got == want, "{method}");
        let path = std::path::Path::new(&summary.output_path);
        let (on_disk, meta) = rci_data::read_dataset(path).unwrap();
        assert!(on_disk == got, "{method}");
        assert_eq!(meta.episodes, ts.len() as u64);
        assert!(meta.extra.get("fit_episodes").is_none());
        let (_, stats) = rci_data::read_meta(path).unwrap();
        assert_eq!(stats.unwrap(), rci_core::DatasetStats::of(&got), "{method}");
        // the redistributions are return-equivalent; Hazard's probabilities are not meant to be
        for ep in got.iter_episodes().filter(|_| method != "hazard") {
            let sum: f64 = ep.costs().iter().map(|&x| f64::from(x)).sum();
            assert!((sum - f64::from(ep.meta.label())).abs() < 1e-5, "{method}");
        }
    }
    whole.stop().await;

    // Half the steps: RCI fits on some of the trajectories, and still costs them all.
    let half = coord(steps / 2, "half").await.unwrap();
    let mut c = coordinator_client(&half).await;
    let mut h = header("rci");
    h.cost_config_json = tiny.into();
    let (got, summary) = label_all(&mut c, h, ts.clone()).await.unwrap();
    assert_eq!(got.num_episodes(), ts.len());
    let (_, meta) = rci_data::read_dataset(std::path::Path::new(&summary.output_path)).unwrap();
    let fitted = meta.extra["fit_episodes"].as_u64().unwrap();
    assert!(fitted > 0 && fitted < ts.len() as u64, "{fitted}");
    for ep in got.iter_episodes() {
        let sum: f64 = ep.costs().iter().map(|&x| f64::from(x)).sum();
        assert!((sum - f64::from(ep.meta.label())).abs() < 1e-5);
    }
    let mut h = header("hazard");
    h.cost_config_json = tiny.into();
    let e = label_all(&mut c, h, ts.clone()).await.unwrap_err();
    assert_eq!(e.code(), Code::ResourceExhausted, "{e:?}");
    assert!(e.message().starts_with("trajectory: "), "{}", e.message());
    let jobs = c
        .list_jobs(v1::ListJobsRequest::default())
        .await
        .unwrap()
        .into_inner()
        .jobs;
    assert_eq!(jobs.len(), 1, "the refused request stored a job");
    // nothing is left on the spool, neither by the labeled request nor by the refused one
    let spool = dir.path().join("half").join("label-spool");
    let left = std::fs::read_dir(&spool).map(|d| d.count()).unwrap_or(0);
    assert_eq!(left, 0, "{}", spool.display());
    half.stop().await;
    red.stop().await;
}

/// A trajectory so wide that its costed answer (observations, next observations, costs)
/// would not fit one gRPC message is refused at the door, naming the field and the limit;
/// the longest one that fits comes back labeled. Before, 300 steps at obs_dim 4096 were
/// taken in and then failed as an opaque "h2 protocol error".
#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn wide_trajectories_come_back_or_are_refused_at_the_door() {
    let dir = tempfile::tempdir().unwrap();
    let red = redistributor(dir.path().join("spool")).await;
    let coord = coordinator(dir.path().join("coord"), &red, 30.0).await;
    let mut c = coordinator_client(&coord).await;
    const WIDE: usize = 4096;
    let h = v1::LabelHeader {
        obs_dim: WIDE as u32,
        act_dim: ACT as u32,
        cost_method: "uniform".into(),
        seed: 1,
        ..Default::default()
    };
    let wide = |len: usize| v1::UserTrajectory {
        observations: (0..len * WIDE).map(|i| (i % 97) as f32 * 0.01).collect(),
        next_observations: Vec::new(),
        actions: vec![0.25; len * ACT],
        rewards: vec![1.0; len],
        first_unsafe: None,
        terminated: false,
    };
    let max = rci_proto::max_episode_steps(WIDE, ACT);
    assert!((200..300).contains(&max), "{max}");
    let (got, summary) = label_all(&mut c, h.clone(), vec![wide(max)])
        .await
        .expect("the longest trajectory that fits");
    assert_eq!((summary.episodes, got.len()), (1, max));
    let e = c
        .label_trajectories(request(h, vec![wide(max + 1)]))
        .await
        .unwrap_err();
    assert_eq!(e.code(), Code::ResourceExhausted, "{e:?}");
    assert!(
        e.message().starts_with("trajectory[0].rewards: ")
            && e.message()
                .contains(&rci_proto::MAX_MESSAGE_BYTES.to_string()),
        "{}",
        e.message()
    );
    coord.stop().await;
    red.stop().await;
}

/// Label requests past `label_max_concurrent` are answered RESOURCE_EXHAUSTED at once; the
/// permit comes back when a request ends, so the next one is served.
#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn label_requests_past_the_cap_are_refused_until_one_ends() {
    let dir = tempfile::tempdir().unwrap();
    let red = redistributor(dir.path().join("spool")).await;
    let coord = coordinator_from(rci_coordinator::CoordinatorConfig {
        label_max_concurrent: 1,
        ..coordinator_config(dir.path().join("coord"), &red)
    })
    .await;
    let mut c = coordinator_client(&coord).await;
    // A request held open (its trajectories come when the test says so) takes the one
    // permit; a second is then refused. Which of two racing calls gets the permit is up to
    // the server, so a round where the held one lost is played again.
    let mut refused = None;
    for _round in 0..20 {
        let (tx, rx) = tokio::sync::mpsc::channel(64);
        let mut held = c.clone();
        let first = tokio::spawn(async move {
            let mut s = held
                .label_trajectories(tokio_stream::wrappers::ReceiverStream::new(rx))
                .await?
                .into_inner();
            let mut n = 0u64;
            while let Some(m) = s.message().await? {
                if let Some(label_response::Msg::Summary(sum)) = m.msg {
                    n = sum.episodes;
                }
            }
            Ok::<_, tonic::Status>(n)
        });
        let mut msgs = rci_proto::stream_end::label_messages(header("uniform"), trajectories());
        tx.send(msgs.remove(0)).await.unwrap(); // the header
        tokio::time::sleep(std::time::Duration::from_millis(100)).await;
        let probe = label_all(&mut c, header("uniform"), trajectories()).await;
        for m in msgs {
            // the held call may have been refused, and its stream closed: nothing to send
            let _ = tx.send(m).await;
        }
        drop(tx);
        match (probe, first.await.unwrap()) {
            (Err(e), Ok(n)) => {
                assert_eq!(
                    n,
                    trajectories().len() as u64,
                    "the held request was labeled"
                );
                refused = Some(e);
                break;
            }
            // the probe took the permit first, or an earlier round's call still held it as
            // it finished: a refusal is always RESOURCE_EXHAUSTED; play again
            (probe, held) => {
                for e in [probe.err(), held.err()].into_iter().flatten() {
                    assert_eq!(e.code(), Code::ResourceExhausted, "{e:?}");
                }
            }
        }
    }
    let refused = refused.expect("the held request never got the permit first in 20 rounds");
    assert_eq!(refused.code(), Code::ResourceExhausted, "{refused:?}");
    assert!(
        refused.message().starts_with("label: ")
            && refused.message().contains("label_max_concurrent"),
        "{}",
        refused.message()
    );
    // the permit comes back when the held request's task ends (just after its last message)
    let deadline = std::time::Instant::now() + std::time::Duration::from_secs(10);
    let summary = loop {
        match label_all(&mut c, header("uniform"), trajectories()).await {
            Ok((_, summary)) => break summary,
            Err(e) if e.code() == Code::ResourceExhausted => {
                assert!(
                    std::time::Instant::now() < deadline,
                    "the permit never came back"
                );
                tokio::time::sleep(std::time::Duration::from_millis(20)).await;
            }
            Err(e) => panic!("{e:?}"),
        }
    };
    assert_eq!(summary.episodes, trajectories().len() as u64);
    coord.stop().await;
    red.stop().await;
}
