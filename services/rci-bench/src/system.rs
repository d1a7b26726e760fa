//! The system rows of `rci bench`: bulk transfer over iceoryx2 and over gRPC against memcpy,
//! end-to-end job throughput with 1, 2 and 4 actors on either bulk path, and the
//! redistributor's inference batching gain. Every figure comes from this run.

use std::time::{Duration, Instant};

use comfy_table::Table;
use rci_cluster::{ActorConfig, CoordinatorConfig, RedistributorConfig};
use rci_envs::{EnvConfig, EnvKind};
use rci_proto::v1;
use rci_rollout::{GenerateConfig, PolicyMix};
use rci_service::BulkPath;

pub fn rows(t: &mut Table, quick: bool) {
    let rt = match tokio::runtime::Builder::new_multi_thread()
        .worker_threads(2)
        .enable_all()
        .build()
    {
        Ok(rt) => rt,
        Err(e) => {
            t.add_row(vec![
                "system rows".into(),
                "-".into(),
                "".into(),
                format!("no runtime: {e}"),
            ]);
            return;
        }
    };
    rt.block_on(bulk_rows(t, quick));
    let dir = match tempfile::tempdir() {
        Ok(d) => d,
        Err(e) => {
            t.add_row(vec![
                "job throughput".into(),
                "-".into(),
                "".into(),
                format!("no scratch dir: {e}"),
            ]);
            return;
        }
    };
    rt.block_on(job_rows(t, quick, dir.path()));
    batching_rows(t, quick);
    rt.block_on(service_batching_rows(t, quick, dir.path()));
}

async fn bulk_rows(t: &mut Table, quick: bool) {
    match rci_shm_bench::measure(quick).await {
        Ok(rows) => {
            for r in rows {
                t.add_row(vec![
                    format!("bulk batch {}: iceoryx2 / gRPC", rci_shm_bench::size_label(r.bytes)),
                    format!("{:.2} / {:.2}", r.shm_decode, r.grpc_decode),
                    "GB/s".into(),
                    format!(
                        "decoded batches: {:.1}x gRPC; in-place verify {:.2} GB/s ({:.1}x); memcpy {:.2} GB/s",
                        r.shm_decode / r.grpc_decode,
                        r.shm_view,
                        r.shm_view / r.grpc_decode,
                        r.memcpy
                    ),
                ]);
            }
        }
        Err(e) => {
            t.add_row(vec![
                "bulk iceoryx2 vs gRPC".into(),
                "-".into(),
                "".into(),
                format!("not run: {e}"),
            ]);
        }
    }
}

/// One generate-and-label job on an in-process cluster of `actors` actors (one rollout
/// thread each) uploading over `path`; trajectories/s from submission to the dataset on disk.
async fn job_throughput(
    dir: &std::path::Path,
    path: BulkPath,
    actors: usize,
    episodes: u64,
) -> anyhow::Result<f64> {
    let tag = format!("{path}-{actors}");
    let prefix = format!("rci-bench-{}-{tag}", std::process::id());
    let red = rci_cluster::redistributor(RedistributorConfig {
        spool_dir: dir.join(&tag).join("spool"),
        bulk_path: path,
        shm_prefix: prefix.clone(),
        grace_s: 1.0,
        ..Default::default()
    })
    .await?;
    let coord = rci_cluster::coordinator(CoordinatorConfig {
        data_dir: dir.join(&tag).join("coord"),
        redistributor: red.uri(),
        poll_ms: 20,
        grace_s: 1.0,
        ..Default::default()
    })
    .await?;
    let mut fleet = Vec::new();
    for i in 0..actors {
        fleet.push(
            rci_cluster::actor(ActorConfig {
                coordinator: coord.uri(),
                redistributor: red.uri(),
                name: format!("bench-{i}"),
                bulk_path: path,
                shm_prefix: prefix.clone(),
                threads: 1,
                poll_ms: 20,
                grace_s: 1.0,
                ..Default::default()
            })
            .await?,
        );
    }
    let mut client = rci_cluster::coordinator_client(&coord).await?;
    let start = Instant::now();
    let job = client
        .submit_job(v1::SubmitJobRequest {
            generate: Some(v1::GenerateSpec {
                env: "highway".into(),
                episodes,
                seed: 1,
                ..Default::default()
            }),
            cost_method: "uniform".into(),
            shard_episodes: 32,
            ..Default::default()
        })
        .await?
        .into_inner();
    let done = rci_cluster::wait_job(&mut client, &job.job_id, Duration::from_secs(600)).await?;
    let secs = start.elapsed().as_secs_f64();
    anyhow::ensure!(
        done.state() == v1::JobState::Succeeded,
        "job ended {:?}: {}",
        done.state(),
        done.error
    );
    for a in fleet {
        a.stop().await;
    }
    coord.stop().await;
    red.stop().await;
    Ok(episodes as f64 / secs)
}

async fn job_rows(t: &mut Table, quick: bool, dir: &std::path::Path) {
    let episodes = if quick { 256 } else { 2048 };
    // The same work in one process without services, on one thread and on every core (best
    // of two each), for the ratios.
    let cfg = GenerateConfig::new(
        EnvConfig::default_for(EnvKind::Highway),
        PolicyMix::mixed(),
        episodes,
        1,
    );
    let embedded_rate = |threads: usize| -> Option<f64> {
        let pool = rayon::ThreadPoolBuilder::new()
            .num_threads(threads)
            .build()
            .ok()?;
        let mut best = 0.0f64;
        for _ in 0..2 {
            let start = Instant::now();
            pool.install(|| rci_rollout::generate(&cfg, &|_| {})).ok()?;
            best = best.max(episodes as f64 / start.elapsed().as_secs_f64());
        }
        Some(best)
    };
    let cores = std::thread::available_parallelism().map_or(1, |n| n.get());
    let embedded = embedded_rate(1);
    let embedded_all = embedded_rate(cores);
    for (threads, rate) in [(1, embedded), (cores, embedded_all)] {
        if let Some(e) = rate {
            t.add_row(vec![
                format!(
                    "job baseline: embedded generate, {threads} thread{}",
                    if threads > 1 { "s" } else { "" }
                ),
                format!("{e:.0}"),
                "traj/s".into(),
                format!(
                    "highway, {episodes} episodes, mixed policy, labeled; no services, no files"
                ),
            ]);
        }
    }
    // One thread, but called shard by shard as an actor does (32 episodes a call): what
    // generating in shards costs before any service is involved.
    let sharded = rayon::ThreadPoolBuilder::new()
        .num_threads(1)
        .build()
        .ok()
        .and_then(|pool| {
            let start = Instant::now();
            for s in (0..episodes).step_by(32) {
                let mut c = cfg.clone();
                c.shard = Some(s..(s + 32).min(episodes));
                pool.install(|| rci_rollout::generate(&c, &|_| {})).ok()?;
            }
            Some(episodes as f64 / start.elapsed().as_secs_f64())
        });
    if let Some(e) = sharded {
        t.add_row(vec![
            "job baseline: embedded, 1 thread, 32-episode calls".into(),
            format!("{e:.0}"),
            "traj/s".into(),
            "the same episodes generated shard by shard, as one actor does".into(),
        ]);
    }
    let embedded = embedded.zip(embedded_all);
    for path in [BulkPath::Grpc, BulkPath::Shm] {
        if path == BulkPath::Shm
            && let Err(why) = rci_shm::shm_available()
        {
            t.add_row(vec![
                "job over shm".into(),
                "-".into(),
                "".into(),
                format!("not run: {why}"),
            ]);
            continue;
        }
        for actors in [1usize, 2, 4] {
            let label = format!(
                "job throughput, {actors} actor{}, bulk {path}",
                if actors > 1 { "s" } else { "" }
            );
            match job_throughput(dir, path, actors, episodes).await {
                Ok(tps) => t.add_row(vec![
                    label,
                    format!("{tps:.0}"),
                    "traj/s".into(),
                    format!(
                        "submit -> Parquet on disk (1 rollout thread per actor){}",
                        embedded
                            .map(|(one, all)| format!(
                                "; {:.2}x embedded 1 thread, {:.2}x all cores",
                                tps / one,
                                tps / all
                            ))
                            .unwrap_or_default()
                    ),
                ]),
                Err(e) => t.add_row(vec![label, "-".into(), "".into(), format!("failed: {e}")]),
            };
        }
    }
}

/// The redistributor's batching policy (length-sorted minibatches of up to 1,024 trajectories
/// whose lengths span at most 8 steps) against one trajectory per forward pass, on the same
/// fitted model and dataset.
fn batching_rows(t: &mut Table, quick: bool) {
    let run = || -> anyhow::Result<(f64, f64, usize)> {
        let episodes = if quick { 256 } else { 1024 };
        let cfg = GenerateConfig::new(
            EnvConfig::default_for(EnvKind::Highway),
            PolicyMix::mixed(),
            episodes,
            3,
        );
        let batch = rci_rollout::generate(&cfg, &|_| {})?;
        // Throughput does not depend on how well the model fits: one epoch is enough.
        let dc = rci_decomp::DecompConfig {
            epochs: 1,
            ..Default::default()
        };
        let mut model = rci_decomp::fit(&batch, &dc, &mut |_| {})?;
        let time = |m: &rci_decomp::ReturnDecomposer| -> anyhow::Result<f64> {
            let start = Instant::now();
            std::hint::black_box(m.redistribute(&batch)?);
            Ok(batch.num_episodes() as f64 / start.elapsed().as_secs_f64())
        };
        let batched = time(&model)?.max(time(&model)?);
        model.set_inference_batching(1, 0)?;
        let single = time(&model)?;
        Ok((batched, single, batch.num_episodes()))
    };
    match run() {
        Ok((batched, single, n)) => {
            t.add_row(vec![
                "redistributor inference, batched".into(),
                format!("{batched:.0}"),
                "traj/s".into(),
                format!("RCI LSTM on {n} highway trajectories: minibatches <= 1024, lengths within 8 steps"),
            ]);
            t.add_row(vec![
                "  one trajectory at a time".into(),
                format!("{single:.0}"),
                "traj/s".into(),
                format!("batching gain {:.1}x", batched / single),
            ]);
        }
        Err(e) => {
            t.add_row(vec![
                "redistributor batching".into(),
                "-".into(),
                "".into(),
                format!("not run: {e}"),
            ]);
        }
    }
}

/// Many clients, one trajectory per `Redistribute` call, all applying one fitted model: the
/// redistributor's cross-request batcher (flush at 1,024 trajectories or 2 ms) against the
/// same server with batching across requests turned off (flush at 1).
async fn service_batching_rows(t: &mut Table, quick: bool, dir: &std::path::Path) {
    let clients = 64usize;
    let per_client = if quick { 4 } else { 16 };
    let singles = match single_trajectories(clients) {
        Ok(s) => s,
        Err(e) => {
            t.add_row(vec![
                "redistributor batching across requests".into(),
                "-".into(),
                "".into(),
                format!("not run: {e}"),
            ]);
            return;
        }
    };
    let mut rates = Vec::new();
    for (tag, max_trajectories) in [("batched", 1024usize), ("unbatched", 1)] {
        match requests_per_s(dir, tag, max_trajectories, &singles, per_client).await {
            Ok(r) => rates.push(r),
            Err(e) => {
                t.add_row(vec![
                    format!("redistributor, {tag} requests"),
                    "-".into(),
                    "".into(),
                    format!("failed: {e}"),
                ]);
                return;
            }
        }
    }
    t.add_row(vec![
        format!("redistributor, {clients} clients x 1-trajectory requests"),
        format!("{:.0}", rates[0]),
        "traj/s".into(),
        "fitted RCI model over gRPC; cross-request batcher: flush at 1024 trajectories or 2 ms"
            .into(),
    ]);
    t.add_row(vec![
        "  same, batching across requests off".into(),
        format!("{:.0}", rates[1]),
        "traj/s".into(),
        format!(
            "one forward pass per request; batching gain {:.1}x",
            rates[0] / rates[1]
        ),
    ]);
}

/// `n` highway episodes, each as its own one-trajectory batch.
fn single_trajectories(n: usize) -> anyhow::Result<Vec<rci_core::TrajectoryBatch>> {
    (0..n as u64)
        .map(|i| {
            let mut cfg = GenerateConfig::new(
                EnvConfig::default_for(EnvKind::Highway),
                PolicyMix::mixed(),
                n as u64,
                5,
            );
            cfg.shard = Some(i..i + 1);
            Ok(rci_rollout::generate(&cfg, &|_| {})?)
        })
        .collect()
}

async fn requests_per_s(
    dir: &std::path::Path,
    tag: &str,
    max_trajectories: usize,
    singles: &[rci_core::TrajectoryBatch],
    per_client: usize,
) -> anyhow::Result<f64> {
    use rci_proto::v1::redistributor_client::RedistributorClient;
    let red = rci_cluster::redistributor(RedistributorConfig {
        spool_dir: dir.join(format!("batching-{tag}")),
        batch_max_trajectories: max_trajectories,
        grace_s: 1.0,
        ..Default::default()
    })
    .await?;
    let channel = rci_cluster::channel(&red).await?;
    let request = |model_id: &str, b: &rci_core::TrajectoryBatch| {
        rci_proto::stream_end::redistribute_messages(
            v1::RedistributeHeader {
                cost_method: "rci".into(),
                // Throughput does not depend on how well the model fits: one epoch.
                cost_config_json: r#"{"decomp":{"epochs":1}}"#.into(),
                model_id: model_id.into(),
                ..Default::default()
            },
            rci_proto::batch_to_chunks(b),
        )
    };
    let mut all = rci_core::TrajectoryBatch::new(singles[0].obs_dim, singles[0].act_dim);
    for b in singles {
        all.extend(b)?;
    }
    let mut client = RedistributorClient::new(channel.clone());
    let model_id = client
        .fit(tokio_stream::iter(request("", &all)))
        .await?
        .into_inner()
        .model_id;
    let start = Instant::now();
    let mut tasks = Vec::new();
    for b in singles {
        let msgs = request(&model_id, b);
        let mut client = RedistributorClient::new(channel.clone());
        tasks.push(tokio::spawn(async move {
            for _ in 0..per_client {
                let mut out = client
                    .redistribute(tokio_stream::iter(msgs.clone()))
                    .await?
                    .into_inner();
                while out.message().await?.is_some() {}
            }
            Ok::<_, tonic::Status>(())
        }));
    }
    for task in tasks {
        task.await??;
    }
    let secs = start.elapsed().as_secs_f64();
    red.stop().await;
    Ok((singles.len() * per_client) as f64 / secs)
}
