//! `rci job submit|status|watch|cancel|list`: a gRPC client of the coordinator.

use std::time::Duration;

use anyhow::Context;
use clap::{Args, Subcommand};
use rci_proto::v1::{self, coordinator_client::CoordinatorClient};

#[derive(Debug, Args)]
pub struct JobArgs {
    /// Coordinator address.
    #[arg(
        long,
        global = true,
        env = "RCI_COORDINATOR",
        default_value = "http://127.0.0.1:50051"
    )]
    addr: String,
    /// The coordinator's API token, sent as `authorization: Bearer <token>`.
    #[arg(long, global = true, env = "RCI_API_TOKEN", hide_env_values = true)]
    token: Option<String>,
    /// PEM CA bundle to verify a TLS coordinator against (connects with TLS).
    #[arg(long, global = true, env = "RCI_TLS_CA")]
    tls_ca: Option<std::path::PathBuf>,
    #[command(subcommand)]
    cmd: JobCmd,
}

#[derive(Debug, Subcommand)]
enum JobCmd {
    /// Submit a generate-and-label job; prints its id (with --watch, follows it to the end).
    Submit(Box<SubmitArgs>),
    /// Label-my-trajectories: stream a DSRL-layout file's episodes to the coordinator,
    /// which stop-labels them at their first `costs > 0` step and redistributes the labels.
    Label(LabelArgs),
    /// A job's state and progress.
    Status { job_id: String },
    /// Follow a job's progress until it finishes.
    Watch { job_id: String },
    /// Cancel a job.
    Cancel { job_id: String },
    /// Recent jobs.
    List {
        #[arg(long, default_value_t = 20)]
        limit: u32,
    },
}

#[derive(Debug, Args)]
struct LabelArgs {
    /// A DSRL-layout HDF5 file (see `rci dataset import`).
    input: std::path::PathBuf,
    /// vanilla | sparse | uniform | hazard | rci
    #[arg(long, default_value = "rci")]
    method: String,
    /// JSON of the cost methods' config (rci_costs::CostConfig).
    #[arg(long)]
    cost_config: Option<String>,
    #[arg(long, default_value_t = 0)]
    seed: u64,
    /// Stop-label noise k (t* moves by up to k steps).
    #[arg(long, default_value_t = 0)]
    label_noise: u32,
    /// Also write the costed trajectories the coordinator streams back as a local dataset.
    #[arg(long)]
    out: Option<std::path::PathBuf>,
}

#[derive(Debug, Args)]
struct SubmitArgs {
    /// highway | reach (omit with --remote-env)
    #[arg(long, required_unless_present = "remote_env")]
    env: Option<String>,
    /// Roll out envs served over rci.v1.Environment at this address instead of a native
    /// simulator (`rci env serve`, examples/python/env_server.py); takes `--policy random`.
    #[arg(long)]
    remote_env: Option<String>,
    /// What to create on the env server (e.g. `highway-v0`).
    #[arg(long, requires = "remote_env")]
    remote_name: Option<String>,
    /// JSON object of settings passed to the env server.
    #[arg(long, requires = "remote_env")]
    remote_config: Option<String>,
    /// random | scripted | mixed
    #[arg(long, default_value = "mixed")]
    policy: String,
    #[arg(long)]
    episodes: u64,
    /// vanilla | sparse | uniform | oracle | hazard | rci
    #[arg(long, default_value = "sparse")]
    method: String,
    #[arg(long, default_value_t = 0)]
    seed: u64,
    /// Stop-label noise k (t* moves by up to k steps).
    #[arg(long, default_value_t = 0)]
    label_noise: u32,
    /// Episodes per shard (0 = the coordinator's default).
    #[arg(long, default_value_t = 0)]
    shard_episodes: u64,
    /// JSON object of env config fields to override.
    #[arg(long)]
    env_config: Option<String>,
    /// JSON of the cost methods' config (rci_costs::CostConfig).
    #[arg(long)]
    cost_config: Option<String>,
    /// Train BCQ-Lagrangian on the dataset (on the cluster's learner) at this budget
    /// percentile (0-100), then evaluate it online. Several (`10,30,50`), or `--train-seeds`
    /// above 1, train every budget x seed as one stacked model (a `train_many` job).
    #[arg(long, value_delimiter = ',')]
    train_budget_percentile: Vec<f64>,
    /// Training seeds per budget: `--seed`, `--seed`+1, ...
    #[arg(long, default_value_t = 1)]
    train_seeds: u64,
    /// quick | paper
    #[arg(long, default_value = "quick")]
    train_preset: String,
    /// Gradient updates (0 = the preset's).
    #[arg(long, default_value_t = 0)]
    train_updates: u64,
    /// What the learner trains: bcql, or a behaviour-cloning baseline (bc-all: every
    /// transition; bc-safe: only trajectories never stopped), which ignores the budget.
    /// A BC baseline trains one run (one budget, one seed).
    #[arg(long, default_value = "bcql")]
    train_learner: String,
    /// Online evaluation episodes after training.
    #[arg(long, default_value_t = 50)]
    eval_episodes: u64,
    /// Idempotency key: submitting again with the same key returns the same job.
    #[arg(long)]
    request_id: Option<String>,
    /// Follow the job until it finishes.
    #[arg(long)]
    watch: bool,
}

pub fn run(a: JobArgs) -> anyhow::Result<()> {
    tokio::runtime::Builder::new_current_thread()
        .enable_all()
        .build()?
        .block_on(run_async(a))
}

async fn run_async(a: JobArgs) -> anyhow::Result<()> {
    let sec = rci_service::Security {
        tls_ca: a.tls_ca.clone(),
        api_token: a.token.clone(),
        ..Default::default()
    };
    let channel = sec
        .endpoint(&a.addr)
        .with_context(|| format!("--addr {} / --tls-ca", a.addr))?
        .connect_timeout(Duration::from_secs(5))
        .connect()
        .await
        .with_context(|| format!("connecting to the coordinator at {}", a.addr))?;
    let mut c = CoordinatorClient::new(sec.authorize(channel, rci_service::Audience::Api)?);
    match a.cmd {
        JobCmd::Submit(s) => {
            let s = *s;
            let policy_mix = match s.policy.as_str() {
                "mixed" => Vec::new(),
                p => vec![v1::PolicyWeight {
                    policy: p.to_string(),
                    weight: 1,
                }],
            };
            // every budget x seed; the coordinator checks them (one stack: one preset and
            // update count, at most 64 runs)
            let specs: Vec<v1::TrainSpec> = s
                .train_budget_percentile
                .iter()
                .flat_map(|&q| (0..s.train_seeds).map(move |k| (q, k)))
                .map(|(q, k)| v1::TrainSpec {
                    budget_percentile: q,
                    preset: s.train_preset.clone(),
                    updates: s.train_updates,
                    eval_episodes: s.eval_episodes,
                    seed: s.seed.wrapping_add(k),
                    learner: s.train_learner.clone(),
                    eval_env: None,
                    bcql_config_json: String::new(),
                    budget: None,
                    dataset_path: String::new(),
                })
                .collect();
            let job = c
                .submit_job(v1::SubmitJobRequest {
                    generate: Some(v1::GenerateSpec {
                        env: s.env.unwrap_or_default(),
                        env_config_json: s.env_config.unwrap_or_default(),
                        policy_mix,
                        episodes: s.episodes,
                        seed: s.seed,
                        label_noise_k: s.label_noise,
                        remote_env: s.remote_env.map(|address| v1::RemoteEnv {
                            address,
                            name: s.remote_name.unwrap_or_default(),
                            config_json: s.remote_config.unwrap_or_default(),
                            spec: None,
                        }),
                    }),
                    cost_method: s.method,
                    cost_config_json: s.cost_config.unwrap_or_default(),
                    shard_episodes: s.shard_episodes,
                    train: (specs.len() == 1).then(|| specs[0].clone()),
                    train_many: if specs.len() > 1 { specs } else { Vec::new() },
                    request_id: s.request_id.unwrap_or_default(),
                })
                .await
                .map_err(status_error)?
                .into_inner();
            println!("{}", job.job_id);
            if s.watch {
                watch(&mut c, job.job_id).await?;
            }
        }
        JobCmd::Label(l) => label(&mut c, l).await?,
        JobCmd::Status { job_id } => {
            let j = c
                .get_job(v1::GetJobRequest { job_id })
                .await
                .map_err(status_error)?
                .into_inner();
            print_job(&j);
        }
        JobCmd::Watch { job_id } => watch(&mut c, job_id).await?,
        JobCmd::Cancel { job_id } => {
            let j = c
                .cancel_job(v1::GetJobRequest { job_id })
                .await
                .map_err(status_error)?
                .into_inner();
            print_job(&j);
        }
        JobCmd::List { limit } => {
            let jobs = c
                .list_jobs(v1::ListJobsRequest { limit })
                .await
                .map_err(status_error)?
                .into_inner()
                .jobs;
            let mut t = comfy_table::Table::new();
            t.set_header([
                "job", "state", "stage", "env", "method", "seed", "episodes", "shards",
            ]);
            for j in &jobs {
                t.add_row(vec![
                    j.job_id.clone(),
                    state_name(j),
                    j.stage.clone(),
                    j.env.clone(),
                    j.cost_method.clone(),
                    j.seed.to_string(),
                    format!("{}/{}", j.episodes_done, j.episodes),
                    format!("{}/{}", j.shards_done, j.shards_total),
                ]);
            }
            println!("{t}");
        }
    }
    Ok(())
}

async fn watch(
    c: &mut CoordinatorClient<rci_service::AuthChannel>,
    job_id: String,
) -> anyhow::Result<()> {
    let mut stream = c
        .watch_job(v1::GetJobRequest { job_id })
        .await
        .map_err(status_error)?
        .into_inner();
    let mut last = None;
    while let Some(j) = stream.message().await.map_err(status_error)? {
        print_job(&j);
        last = Some(j);
    }
    match last {
        Some(j) if j.state() == v1::JobState::Succeeded => Ok(()),
        Some(j) => anyhow::bail!("job {} ended {}: {}", j.job_id, state_name(&j), j.error),
        None => anyhow::bail!("the coordinator sent no snapshot"),
    }
}

fn state_name(j: &v1::Job) -> String {
    j.state()
        .as_str_name()
        .trim_start_matches("JOB_STATE_")
        .to_ascii_lowercase()
}

fn print_job(j: &v1::Job) {
    let mut line = format!(
        "{} {} stage={} episodes={}/{} shards={}/{} steps={}",
        j.job_id,
        state_name(j),
        j.stage,
        j.episodes_done,
        j.episodes,
        j.shards_done,
        j.shards_total,
        j.steps_done
    );
    if !j.output_path.is_empty() {
        line += &format!(" output={}", j.output_path);
    }
    if let Some(t) = &j.train {
        line += &train_line(t);
    }
    if !j.error.is_empty() {
        line += &format!(" error={:?}", j.error);
    }
    println!("{line}");
    // a train_many job: one line per run, in spec order
    for t in &j.train_many {
        println!("  {}", train_line(t).trim_start());
    }
}

fn train_line(t: &v1::TrainResponse) -> String {
    let mut line = format!(
        " run={} budget={:.4} updates={} lambda={:.3}",
        t.run_id, t.budget, t.updates, t.lambda
    );
    if let Some(e) = &t.eval {
        line += &format!(
            " violation_rate={:.3} return={:.2}±{:.2}",
            e.violation_rate, e.mean_return, e.return_se
        );
    }
    line
}

/// Stream a DSRL file through LabelTrajectories; print the summary, keep the costed batch
/// with `--out`.
async fn label(
    c: &mut CoordinatorClient<rci_service::AuthChannel>,
    l: LabelArgs,
) -> anyhow::Result<()> {
    use v1::label_response::Msg;
    let file = rci_interop::dsrl::read(&l.input)?;
    let header = v1::LabelHeader {
        obs_dim: file.obs_dim as u32,
        act_dim: file.act_dim as u32,
        cost_method: l.method.clone(),
        cost_config_json: l.cost_config.clone().unwrap_or_default(),
        seed: l.seed,
        label_noise_k: l.label_noise,
    };
    let trajectories: Vec<v1::UserTrajectory> = (0..file.episodes.len())
        .map(|i| {
            let raw = &file.episodes[i];
            v1::UserTrajectory {
                observations: raw.observations.clone(),
                next_observations: raw.next_observations.clone(),
                actions: raw.actions.clone(),
                rewards: raw.rewards.clone(),
                first_unsafe: file.first_unsafe(i).map(|t| t as u32),
                terminated: raw.terminated.last().copied().unwrap_or(false),
            }
        })
        .collect();
    let sent = trajectories.len();
    let messages = rci_proto::stream_end::label_messages(header, trajectories);
    let mut stream = c
        .label_trajectories(tokio_stream::iter(messages))
        .await
        .map_err(status_error)?
        .into_inner();
    let mut chunks = Vec::new();
    let mut summary = None;
    while let Some(m) = stream.message().await.map_err(status_error)? {
        match m.msg {
            Some(Msg::Chunk(ch)) => chunks.push(ch),
            Some(Msg::Summary(s)) => summary = Some(s),
            None => {}
        }
    }
    let s = summary.context("the coordinator ended the stream without a summary")?;
    println!(
        "job {}: {} of {sent} episodes labeled ({} steps kept, {} costs); the coordinator wrote {}",
        s.job_id, s.episodes, s.steps, l.method, s.output_path
    );
    if let Some(out) = &l.out {
        let batch = rci_proto::chunk::chunks_to_batch(chunks)?;
        let mut meta = rci_data::DatasetMeta::new(
            "user",
            serde_json::json!({ "obs_dim": batch.obs_dim, "act_dim": batch.act_dim }),
            rci_core::StopLabeler::new(l.label_noise),
            l.seed,
            &batch,
        );
        meta.extra
            .insert("cost_method".into(), l.method.clone().into());
        meta.extra.insert("job_id".into(), s.job_id.clone().into());
        meta.extra
            .insert("source".into(), "label_trajectories".into());
        rci_data::write_dataset(out, &batch, &meta)?;
        println!("costed trajectories written to {}", out.display());
    }
    Ok(())
}

fn status_error(s: tonic::Status) -> anyhow::Error {
    anyhow::anyhow!("{:?}: {}", s.code(), s.message())
}
