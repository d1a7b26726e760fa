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
    let cfg = rci_costs::CostConfig {
        seed: h.seed,
        ..Default::default()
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
        let mut stream = c
            .label_trajectories(request(header(method), ts.clone()))
            .await
            .expect("label")
            .into_inner();
        let mut asm = Assembler::new();
        let mut summary = None;
        while let Some(m) = stream.message().await.unwrap() {
            match m.msg {
                Some(label_response::Msg::Chunk(ch)) => asm.push(ch).unwrap(),
                Some(label_response::Msg::Summary(s)) => summary = Some(s),
                None => panic!("empty response"),
            }
        }
        let got = asm.finish().unwrap().unwrap();
        let summary = summary.expect("a summary");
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
