//! A session with an env server as a [`BatchEnv`].
//!
//! Rollouts run on plain worker threads (rayon), so a session owns a current-thread tokio
//! runtime and blocks on it for each request: one round trip per lockstep of all active
//! slots, and one per batch of resets. Nothing from the server is trusted: each answer must
//! name exactly the slots asked for, with the declared lengths and finite values, and the
//! client ends an episode at the spec's `max_steps` even if the server never does.

use rci_envs::{BatchEnv, EnvError, StepInfo};
use rci_proto::v1::environment_client::EnvironmentClient;
use rci_proto::v1::{self, env_request, env_response};
use rci_proto::{MAX_MESSAGE_BYTES, endpoint_uri};
use tokio::sync::mpsc;
use tokio_stream::wrappers::ReceiverStream;
use tonic::Streaming;
use tonic::transport::Endpoint;

use crate::{ANSWER_TIMEOUT, MAX_SLOTS, RemoteEnvConfig, RemoteSpec};

/// One session of `slots` envs on an env server.
pub struct Session {
    tx: Option<mpsc::Sender<v1::EnvRequest>>,
    rx: Streaming<v1::EnvResponse>,
    address: String,
    spec: RemoteSpec,
    obs: Vec<f32>,
    /// Steps taken in each slot's current episode (the client-side time limit).
    steps: Vec<usize>,
    /// Last, so the stream is closed while the runtime can still run it.
    rt: tokio::runtime::Runtime,
}

impl std::fmt::Debug for Session {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("Session")
            .field("address", &self.address)
            .field("slots", &self.steps.len())
            .field("spec", &self.spec)
            .finish()
    }
}

/// Connect, send `create` and read its answer.
async fn start(
    address: &str,
    name: &str,
    config_json: &str,
    slots: usize,
) -> Result<
    (
        mpsc::Sender<v1::EnvRequest>,
        Streaming<v1::EnvResponse>,
        v1::EnvSpec,
    ),
    String,
> {
    let endpoint = Endpoint::from_shared(endpoint_uri(address))
        .map_err(|e| format!("bad address `{address}`: {e}"))?
        .connect_timeout(std::time::Duration::from_secs(5))
        .tcp_nodelay(true);
    let channel = endpoint
        .connect()
        .await
        .map_err(|e| format!("cannot reach the env server at {address}: {e}"))?;
    let mut client = EnvironmentClient::new(channel)
        .max_decoding_message_size(MAX_MESSAGE_BYTES)
        .max_encoding_message_size(MAX_MESSAGE_BYTES);
    let (tx, requests) = mpsc::channel(2);
    // Queued before the call: a server may send its headers only with its first answer.
    tx.send(v1::EnvRequest {
        request: Some(env_request::Request::Create(v1::CreateEnv {
            name: name.into(),
            config_json: config_json.into(),
            slots: slots as u32,
        })),
    })
    .await
    .map_err(|_| "the request stream closed".to_string())?;
    let call = client.session(ReceiverStream::new(requests));
    let mut rx = tokio::time::timeout(ANSWER_TIMEOUT, call)
        .await
        .map_err(|_| format!("no answer within {ANSWER_TIMEOUT:?}"))?
        .map_err(status_text)?
        .into_inner();
    match answer(&mut rx).await? {
        env_response::Response::Created(spec) => Ok((tx, rx, spec)),
        env_response::Response::Timestep(_) => {
            Err("answered `create` with a timestep, not `created`".into())
        }
    }
}

fn status_text(s: tonic::Status) -> String {
    format!("{:?}: {}", s.code(), s.message())
}

/// The next answer, within [`ANSWER_TIMEOUT`].
async fn answer(rx: &mut Streaming<v1::EnvResponse>) -> Result<env_response::Response, String> {
    match tokio::time::timeout(ANSWER_TIMEOUT, rx.message()).await {
        Err(_) => Err(format!("no answer within {ANSWER_TIMEOUT:?}")),
        Ok(Err(s)) => Err(status_text(s)),
        Ok(Ok(None)) => Err("the server ended the session".into()),
        Ok(Ok(Some(r))) => r
            .response
            .ok_or_else(|| "an answer with no response set".to_string()),
    }
}

/// Ask the server at `address` what `name` with `config_json` is: one session of one env,
/// created and closed. This is how a job's [`RemoteSpec`] is found at submission.
pub async fn describe(address: &str, name: &str, config_json: &str) -> Result<RemoteSpec, String> {
    let (tx, mut rx, spec) = start(address, name, config_json, 1).await?;
    let spec = RemoteSpec::from_wire(&spec);
    drop(tx);
    // Let the server close its side (bounded: an answer it still owes is not waited for).
    let _ = tokio::time::timeout(std::time::Duration::from_secs(1), rx.message()).await;
    spec
}

impl Session {
    /// Open a session of `slots` envs of `cfg` and check that the server still describes
    /// them as `cfg.spec`.
    pub fn open(cfg: &RemoteEnvConfig, slots: usize) -> Result<Self, EnvError> {
        let fail = |m: String| EnvError::Remote(format!("{}: {m}", cfg.address));
        if slots == 0 || slots > MAX_SLOTS {
            return Err(fail(format!("{slots} slots is outside 1..={MAX_SLOTS}")));
        }
        let rt = tokio::runtime::Builder::new_current_thread()
            .enable_all()
            .build()
            .map_err(|e| fail(format!("runtime: {e}")))?;
        let (tx, rx, spec) = rt
            .block_on(start(&cfg.address, &cfg.name, &cfg.config_json, slots))
            .map_err(fail)?;
        let spec = RemoteSpec::from_wire(&spec).map_err(fail)?;
        if spec != cfg.spec {
            return Err(fail(format!(
                "the server now describes `{}` as {spec:?}; the job was accepted for {:?}",
                cfg.name, cfg.spec
            )));
        }
        Ok(Self {
            tx: Some(tx),
            rx,
            address: cfg.address.clone(),
            obs: vec![0.0; slots * spec.obs_dim],
            steps: vec![0; slots],
            spec,
            rt,
        })
    }

    pub fn spec(&self) -> &RemoteSpec {
        &self.spec
    }

    fn fail(&self, m: impl std::fmt::Display) -> EnvError {
        EnvError::Remote(format!("{}: {m}", self.address))
    }

    /// Send one request and read its timestep.
    fn request(&mut self, request: env_request::Request) -> Result<v1::TimeStep, EnvError> {
        let tx = self.tx.as_ref().expect("open until dropped");
        let rx = &mut self.rx;
        let got = self.rt.block_on(async {
            tx.send(v1::EnvRequest {
                request: Some(request),
            })
            .await
            .map_err(|_| "the session is closed".to_string())?;
            answer(rx).await
        });
        match got.map_err(|m| self.fail(m))? {
            env_response::Response::Timestep(t) => Ok(t),
            env_response::Response::Created(_) => Err(self.fail("answered with `created` again")),
        }
    }

    /// Check that `t` answers for `slots` and copy its observations in.
    fn take_observations(&mut self, t: &v1::TimeStep, slots: &[u32]) -> Result<(), EnvError> {
        if t.slots != slots {
            return Err(self.fail(format!(
                "timestep.slots: answered for {:?}, asked for {slots:?}",
                t.slots
            )));
        }
        let d = self.spec.obs_dim;
        if t.observations.len() != slots.len() * d {
            return Err(self.fail(format!(
                "timestep.observations: {} values for {} slots of {d}",
                t.observations.len(),
                slots.len()
            )));
        }
        if let Some(j) = t.observations.iter().position(|x| !x.is_finite()) {
            return Err(self.fail(format!(
                "timestep.observations[{j}]: {} is not finite",
                t.observations[j]
            )));
        }
        for (row, &i) in t.observations.chunks_exact(d).zip(slots) {
            let i = i as usize;
            self.obs[i * d..(i + 1) * d].copy_from_slice(row);
        }
        Ok(())
    }

    /// Check a per-step field's length: `n` when reported, else 0 (or `n`: a server may
    /// send what its spec does not promise, and it is then ignored).
    fn check_len(&self, field: &str, got: usize, n: usize, reported: bool) -> Result<(), EnvError> {
        if got == n || (!reported && got == 0) {
            Ok(())
        } else {
            Err(self.fail(format!(
                "timestep.{field}: {got} values for {n} slots{}",
                if reported { "" } else { " (or none)" }
            )))
        }
    }
}

impl Drop for Session {
    fn drop(&mut self) {
        // End the request stream and give the server a moment to close its side.
        drop(self.tx.take());
        let rx = &mut self.rx;
        let _ = self.rt.block_on(async {
            tokio::time::timeout(std::time::Duration::from_secs(1), rx.message()).await
        });
    }
}

impl BatchEnv for Session {
    fn slots(&self) -> usize {
        self.steps.len()
    }
    fn obs_dim(&self) -> usize {
        self.spec.obs_dim
    }
    fn act_dim(&self) -> usize {
        self.spec.act_dim
    }
    fn unsafe_radius(&self) -> f32 {
        self.spec.unsafe_radius
    }
    fn observations(&self) -> &[f32] {
        &self.obs
    }

    fn reset_slots(&mut self, resets: &[(usize, u64)]) -> Result<(), EnvError> {
        if resets.is_empty() {
            return Ok(());
        }
        let slots: Vec<u32> = resets.iter().map(|&(i, _)| i as u32).collect();
        let t = self.request(env_request::Request::Reset(v1::ResetEnv {
            slots: slots.clone(),
            seeds: resets.iter().map(|&(_, s)| s).collect(),
        }))?;
        self.take_observations(&t, &slots)?;
        for &(i, _) in resets {
            self.steps[i] = 0;
        }
        Ok(())
    }

    fn step_active(
        &mut self,
        actions: &[f32],
        active: &[bool],
        infos: &mut [StepInfo],
    ) -> Result<(), EnvError> {
        let a = self.spec.act_dim;
        let slots: Vec<u32> = (0..self.steps.len())
            .filter(|&i| active[i])
            .map(|i| i as u32)
            .collect();
        if slots.is_empty() {
            return Ok(());
        }
        let mut sent = Vec::with_capacity(slots.len() * a);
        for &i in &slots {
            let i = i as usize;
            sent.extend_from_slice(&actions[i * a..(i + 1) * a]);
        }
        let t = self.request(env_request::Request::Step(v1::StepEnv {
            slots: slots.clone(),
            actions: sent,
        }))?;
        self.take_observations(&t, &slots)?;
        let n = slots.len();
        self.check_len("rewards", t.rewards.len(), n, true)?;
        self.check_len("terminated", t.terminated.len(), n, true)?;
        self.check_len("truncated", t.truncated.len(), n, true)?;
        self.check_len(
            "unsafe_event",
            t.unsafe_event.len(),
            n,
            self.spec.reports_unsafe,
        )?;
        self.check_len("margin", t.margin.len(), n, self.spec.reports_margin)?;
        if let Some(k) = t.rewards.iter().position(|r| !r.is_finite()) {
            return Err(self.fail(format!(
                "timestep.rewards[{k}]: {} is not finite",
                t.rewards[k]
            )));
        }
        if let Some(k) = t.margin.iter().position(|m| m.is_nan()) {
            return Err(self.fail(format!("timestep.margin[{k}]: NaN")));
        }
        for (k, &i) in slots.iter().enumerate() {
            let i = i as usize;
            self.steps[i] += 1;
            infos[i] = StepInfo {
                reward: t.rewards[k],
                terminated: t.terminated[k],
                truncated: t.truncated[k] || self.steps[i] >= self.spec.max_steps,
                unsafe_event: self.spec.reports_unsafe && t.unsafe_event[k],
                // f32::MAX is the rollout's "no hazard in sight".
                hazard_margin: if self.spec.reports_margin {
                    t.margin[k]
                } else {
                    f32::MAX
                },
            };
        }
        Ok(())
    }
}
