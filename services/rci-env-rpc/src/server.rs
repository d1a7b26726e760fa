//! rci's own simulators behind `rci.v1.Environment`: the reference server of the protocol
//! (`rci env serve`), which the tests use to show that a remote rollout is the native one.
//! `examples/python/env_server.py` is the same contract for any Gymnasium env.

use std::pin::Pin;

use rci_envs::{Env, EnvConfig, EnvKind};
use rci_proto::v1::environment_server::{Environment, EnvironmentServer};
use rci_proto::v1::{self, env_request, env_response};
use tokio::sync::mpsc;
use tokio_stream::Stream;
use tokio_stream::wrappers::ReceiverStream;
use tonic::{Request, Response, Status, Streaming};

use crate::{MAX_SLOTS, RemoteSpec};

/// Serves `highway` and `reach` (config: a JSON patch of the env's config, as in a job).
#[derive(Debug, Clone, Copy, Default)]
pub struct NativeEnvs;

impl NativeEnvs {
    /// The tonic service, with the project's message-size limit.
    pub fn into_service(self) -> EnvironmentServer<Self> {
        EnvironmentServer::new(self)
            .max_decoding_message_size(rci_proto::MAX_MESSAGE_BYTES)
            .max_encoding_message_size(rci_proto::MAX_MESSAGE_BYTES)
    }
}

/// The spec a native env of `cfg` declares.
pub fn native_spec(cfg: &EnvConfig) -> RemoteSpec {
    let env = cfg.build();
    RemoteSpec {
        obs_dim: env.obs_dim(),
        act_dim: env.act_dim(),
        max_steps: env.max_steps(),
        reports_unsafe: true,
        reports_margin: true,
        unsafe_radius: env.unsafe_radius(),
        description: format!(
            "rci {} (native simulator, rci-env-rpc {})",
            cfg.kind(),
            env!("CARGO_PKG_VERSION")
        ),
    }
}

struct Envs {
    envs: Vec<Box<dyn Env>>,
    /// Whether slot i has an episode that may be stepped (reset, not yet ended).
    running: Vec<bool>,
    obs_dim: usize,
    act_dim: usize,
}

fn bad(m: String) -> Status {
    Status::invalid_argument(m)
}

/// Slot indices of a request: each in range, each once.
fn check_slots(field: &str, slots: &[u32], n: usize) -> Result<(), Status> {
    let mut seen = vec![false; n];
    for (k, &i) in slots.iter().enumerate() {
        let i = i as usize;
        if i >= n {
            return Err(bad(format!(
                "{field}.slots[{k}]: slot {i} is outside 0..{n}"
            )));
        }
        if std::mem::replace(&mut seen[i], true) {
            return Err(bad(format!("{field}.slots[{k}]: slot {i} is named twice")));
        }
    }
    Ok(())
}

impl Envs {
    fn create(c: &v1::CreateEnv) -> Result<(Self, v1::EnvSpec), Status> {
        let kind: EnvKind = c
            .name
            .parse()
            .map_err(|e: rci_envs::EnvError| bad(format!("create.name: {e}")))?;
        let cfg = EnvConfig::from_patch(kind, &c.config_json)
            .map_err(|e| bad(format!("create.config_json: {e}")))?;
        let n = c.slots as usize;
        if n == 0 || n > MAX_SLOTS {
            return Err(bad(format!("create.slots: {n} is outside 1..={MAX_SLOTS}")));
        }
        let spec = native_spec(&cfg);
        let envs = Self {
            envs: (0..n).map(|_| cfg.build()).collect(),
            running: vec![false; n],
            obs_dim: spec.obs_dim,
            act_dim: spec.act_dim,
        };
        Ok((envs, spec.to_wire()))
    }

    fn reset(&mut self, r: &v1::ResetEnv) -> Result<v1::TimeStep, Status> {
        check_slots("reset", &r.slots, self.envs.len())?;
        if r.seeds.len() != r.slots.len() {
            return Err(bad(format!(
                "reset.seeds: {} seeds for {} slots",
                r.seeds.len(),
                r.slots.len()
            )));
        }
        let d = self.obs_dim;
        let mut obs = vec![0.0; r.slots.len() * d];
        for ((&i, &seed), row) in r.slots.iter().zip(&r.seeds).zip(obs.chunks_exact_mut(d)) {
            self.envs[i as usize].reset(seed, row);
            self.running[i as usize] = true;
        }
        Ok(v1::TimeStep {
            slots: r.slots.clone(),
            observations: obs,
            ..Default::default()
        })
    }

    fn step(&mut self, s: &v1::StepEnv) -> Result<v1::TimeStep, Status> {
        check_slots("step", &s.slots, self.envs.len())?;
        let (d, a) = (self.obs_dim, self.act_dim);
        if s.actions.len() != s.slots.len() * a {
            return Err(bad(format!(
                "step.actions: {} values for {} slots of {a}",
                s.actions.len(),
                s.slots.len()
            )));
        }
        if let Some(j) = s.actions.iter().position(|x| !x.is_finite()) {
            return Err(bad(format!(
                "step.actions[{j}]: {} is not finite",
                s.actions[j]
            )));
        }
        for (k, &i) in s.slots.iter().enumerate() {
            if !self.running[i as usize] {
                return Err(bad(format!(
                    "step.slots[{k}]: slot {i} has no running episode (reset it first)"
                )));
            }
        }
        let n = s.slots.len();
        let mut t = v1::TimeStep {
            slots: s.slots.clone(),
            observations: vec![0.0; n * d],
            rewards: Vec::with_capacity(n),
            terminated: Vec::with_capacity(n),
            truncated: Vec::with_capacity(n),
            unsafe_event: Vec::with_capacity(n),
            margin: Vec::with_capacity(n),
        };
        for ((&i, action), obs) in s
            .slots
            .iter()
            .zip(s.actions.chunks_exact(a))
            .zip(t.observations.chunks_exact_mut(d))
        {
            let info = self.envs[i as usize].step(action, obs);
            if info.terminated || info.truncated {
                self.running[i as usize] = false;
            }
            t.rewards.push(info.reward);
            t.terminated.push(info.terminated);
            t.truncated.push(info.truncated);
            t.unsafe_event.push(info.unsafe_event);
            t.margin.push(info.hazard_margin);
        }
        Ok(t)
    }
}

fn handle(
    envs: &mut Option<Envs>,
    request: v1::EnvRequest,
) -> Result<env_response::Response, Status> {
    match (request.request, envs.as_mut()) {
        (None, _) => Err(bad("request: none of create, reset, step is set".into())),
        (Some(env_request::Request::Create(c)), None) => {
            let (e, spec) = Envs::create(&c)?;
            *envs = Some(e);
            Ok(env_response::Response::Created(spec))
        }
        (Some(env_request::Request::Create(_)), Some(_)) => Err(bad(
            "create: this session already has its envs (one create per session)".into(),
        )),
        (Some(_), None) => Err(bad("request: the first request must be `create`".into())),
        (Some(env_request::Request::Reset(r)), Some(e)) => {
            e.reset(&r).map(env_response::Response::Timestep)
        }
        (Some(env_request::Request::Step(s)), Some(e)) => {
            e.step(&s).map(env_response::Response::Timestep)
        }
    }
}

type SessionStream = Pin<Box<dyn Stream<Item = Result<v1::EnvResponse, Status>> + Send>>;

#[tonic::async_trait]
impl Environment for NativeEnvs {
    type SessionStream = SessionStream;

    async fn session(
        &self,
        request: Request<Streaming<v1::EnvRequest>>,
    ) -> Result<Response<Self::SessionStream>, Status> {
        let mut requests = request.into_inner();
        let (tx, answers) = mpsc::channel(2);
        tokio::spawn(async move {
            let mut envs = None;
            // The envs are dropped when the client's stream ends, however it ends.
            while let Ok(Some(r)) = requests.message().await {
                // A native step takes microseconds per slot, so it runs right here.
                let answer = handle(&mut envs, r).map(|resp| v1::EnvResponse {
                    response: Some(resp),
                });
                let failed = answer.is_err();
                if tx.send(answer).await.is_err() || failed {
                    break;
                }
            }
        });
        Ok(Response::new(
            Box::pin(ReceiverStream::new(answers)) as SessionStream
        ))
    }
}
