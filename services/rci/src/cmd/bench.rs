//! `rci bench`: the flags of the benchmark table; the measuring lives in `rci-bench`.

use std::path::PathBuf;

use clap::Args;

#[derive(Debug, Args)]
pub struct BenchArgs {
    /// Smaller workloads (for a smoke run).
    #[arg(long)]
    pub quick: bool,
    /// Skip the Python highway-env reference.
    #[arg(long)]
    pub no_python: bool,
    /// Skip the learner rows (BCQ-L, LSTM, PPO, memory).
    #[arg(long)]
    pub no_learners: bool,
    /// Skip the system rows (bulk transfer, job throughput, redistributor batching).
    #[arg(long)]
    pub no_system: bool,
    /// Only the system rows.
    #[arg(long)]
    pub system_only: bool,
    /// Only the stacked BCQ-L rows (K runs as one model against one run alone).
    #[arg(long)]
    pub stacked_only: bool,
    /// Only the matmul ceilings and the BCQ-L update rows (f32, bf16, PyTorch beside them).
    #[arg(long)]
    pub bcql_only: bool,
    /// Only the policy-serving rows (in process and over gRPC, batch 1 and 256, merging).
    #[arg(long)]
    pub policy_only: bool,
    /// Only the env-protocol rows (rollouts in process against over rci.v1.Environment, and
    /// highway-env stepped in Python against served by env_server.py).
    #[arg(long)]
    pub env_rpc_only: bool,
    /// Where the Parquet round trip writes its scratch file.
    #[arg(long, default_value = "target/bench-scratch")]
    pub scratch: PathBuf,
}

pub fn run(a: BenchArgs) -> anyhow::Result<()> {
    println!("{}", crate::provenance().line());
    rci_bench::run(&rci_bench::Options {
        quick: a.quick,
        no_python: a.no_python,
        no_learners: a.no_learners,
        no_system: a.no_system,
        system_only: a.system_only,
        stacked_only: a.stacked_only,
        bcql_only: a.bcql_only,
        policy_only: a.policy_only,
        env_rpc_only: a.env_rpc_only,
        scratch: a.scratch,
    })
}
