//! `rci env scene|replay`: highway scenes in and out, for parity checks against highway-env;
//! `rci env serve`: rci's simulators over `rci.v1.Environment` (the reference env server).

use std::path::PathBuf;

use anyhow::Context;
use clap::Subcommand;
use rci_envs::Env;
use rci_envs::highway::{HighwayConfig, HighwayEnv, Scene, replay};

#[derive(Debug, Subcommand)]
pub enum EnvCmd {
    /// Dump the highway scene a seed's reset produces, as JSON.
    Scene {
        #[arg(long, default_value_t = 0)]
        seed: u64,
        /// Output JSON file (stdout when absent).
        #[arg(long)]
        out: Option<PathBuf>,
    },
    /// Step the native highway from a scene with given actions; dump every vehicle per step.
    Replay {
        /// Scene JSON (as `rci env scene` writes, or exported from highway-env).
        #[arg(long)]
        scene: PathBuf,
        /// JSON array of [acceleration, steering] actions in [-1, 1].
        #[arg(long)]
        actions: PathBuf,
        /// Output JSON file (stdout when absent).
        #[arg(long)]
        out: Option<PathBuf>,
    },
    /// Serve the native simulators (`highway`, `reach`) over rci.v1.Environment, the protocol
    /// a job's `remote_env` rolls out (examples/python/env_server.py serves Gymnasium envs).
    Serve {
        #[arg(long, default_value = "127.0.0.1:50060")]
        listen: String,
    },
}

pub fn run(cmd: EnvCmd) -> anyhow::Result<()> {
    match cmd {
        EnvCmd::Scene { seed, out } => {
            let mut env = HighwayEnv::new(HighwayConfig::default());
            let mut obs = vec![0.0; env.obs_dim()];
            env.reset(seed, &mut obs);
            emit(out, &env.dump_scene().to_json_string()?)
        }
        EnvCmd::Replay {
            scene,
            actions,
            out,
        } => {
            let scene_text = std::fs::read_to_string(&scene)
                .with_context(|| format!("reading {}", scene.display()))?;
            let scene = Scene::from_json_str(&scene_text)
                .with_context(|| format!("scene {}", scene.display()))?;
            let text = std::fs::read_to_string(&actions)
                .with_context(|| format!("reading {}", actions.display()))?;
            let acts: Vec<[f32; 2]> = serde_json::from_str(&text).with_context(|| {
                format!(
                    "{}: expected a JSON array of [acceleration, steering] pairs",
                    actions.display()
                )
            })?;
            let dump = replay(&scene, &acts)?;
            emit(out, &serde_json::to_string(&dump)?)
        }
        EnvCmd::Serve { listen } => tokio::runtime::Runtime::new()?.block_on(async {
            let listener = tokio::net::TcpListener::bind(&listen)
                .await
                .with_context(|| format!("binding --listen {listen}"))?;
            eprintln!(
                "serving highway and reach on {} (Ctrl-C stops)",
                listener.local_addr()?
            );
            rci_env_rpc::serve(listener, rci_service::shutdown_signal()).await?;
            Ok(())
        }),
    }
}

fn emit(out: Option<PathBuf>, text: &str) -> anyhow::Result<()> {
    match out {
        Some(p) => std::fs::write(&p, text).with_context(|| format!("writing {}", p.display())),
        None => {
            println!("{text}");
            Ok(())
        }
    }
}
