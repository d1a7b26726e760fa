//! The protocol's contract from both ends: the reference server steps exactly what the
//! native envs step and refuses requests out of contract by field; the client refuses a
//! server that changed its spec or answers out of contract, and ends episodes at the spec's
//! time limit when the server never does.

use std::pin::Pin;

use rci_env_rpc::server::native_spec;
use rci_env_rpc::{RemoteEnvConfig, RemoteSpec, Session};
use rci_envs::{BatchEnv, Env, EnvConfig, EnvKind, StepInfo, VecEnv};
use rci_proto::v1::environment_client::EnvironmentClient;
use rci_proto::v1::environment_server::{Environment, EnvironmentServer};
use rci_proto::v1::{self, env_request, env_response};
use tokio_stream::Stream;
use tonic::{Request, Response, Status, Streaming};

/// A server on a loopback port, on its own runtime thread (sessions block on their own).
fn spawn<S>(svc: EnvironmentServer<S>) -> String
where
    S: Environment,
{
    let std_listener = std::net::TcpListener::bind("127.0.0.1:0").unwrap();
    let addr = std_listener.local_addr().unwrap();
    std_listener.set_nonblocking(true).unwrap();
    std::thread::spawn(move || {
        let rt = tokio::runtime::Runtime::new().unwrap();
        rt.block_on(async move {
            let listener = tokio::net::TcpListener::from_std(std_listener).unwrap();
            tonic::transport::Server::builder()
                .add_service(svc)
                .serve_with_incoming(tokio_stream::wrappers::TcpListenerStream::new(listener))
                .await
                .unwrap();
        });
    });
    addr.to_string()
}

fn native_server() -> String {
    spawn(rci_env_rpc::NativeEnvs.into_service())
}

fn config(address: &str, name: &str, spec: RemoteSpec) -> RemoteEnvConfig {
    RemoteEnvConfig {
        address: address.into(),
        name: name.into(),
        config_json: String::new(),
        spec,
    }
}

#[test]
fn the_reference_server_steps_what_the_native_envs_step() {
    let addr = native_server();
    let env = EnvConfig::default_for(EnvKind::Highway);
    let mut remote = Session::open(&config(&addr, "highway", native_spec(&env)), 3).unwrap();
    let mut local = VecEnv::new((0..3).map(|_| env.build()).collect::<Vec<Box<dyn Env>>>());
    let resets = [(0, 11), (1, 12), (2, 13)];
    remote.reset_slots(&resets).unwrap();
    BatchEnv::reset_slots(&mut local, &resets).unwrap();
    assert_eq!(remote.observations(), BatchEnv::observations(&local));
    let (mut ri, mut li) = (vec![StepInfo::default(); 3], vec![StepInfo::default(); 3]);
    let active = [true, false, true];
    for t in 0..5 {
        let actions: Vec<f32> = (0..6).map(|k| ((t * 6 + k) as f32 * 0.37).sin()).collect();
        remote.step_active(&actions, &active, &mut ri).unwrap();
        BatchEnv::step_active(&mut local, &actions, &active, &mut li).unwrap();
        assert_eq!(
            remote.observations(),
            BatchEnv::observations(&local),
            "step {t}"
        );
        assert_eq!(ri, li, "step {t}");
    }
}

#[test]
fn a_session_refuses_a_server_whose_spec_changed() {
    let addr = native_server();
    let mut spec = native_spec(&EnvConfig::default_for(EnvKind::Reach));
    spec.max_steps += 1;
    let e = Session::open(&config(&addr, "reach", spec), 2)
        .unwrap_err()
        .to_string();
    assert!(e.contains("now describes"), "{e}");
    let e = Session::open(
        &config(
            &addr,
            "mars",
            native_spec(&EnvConfig::default_for(EnvKind::Reach)),
        ),
        1,
    )
    .unwrap_err()
    .to_string();
    assert!(e.contains("create.name"), "{e}");
}

/// Raw requests on one session; the answer to the last, or its status.
async fn raw(addr: &str, requests: Vec<env_request::Request>) -> Result<v1::EnvResponse, Status> {
    let mut client = EnvironmentClient::connect(format!("http://{addr}"))
        .await
        .unwrap();
    let n = requests.len();
    let stream = tokio_stream::iter(
        requests
            .into_iter()
            .map(|r| v1::EnvRequest { request: Some(r) }),
    );
    let mut answers = client.session(stream).await?.into_inner();
    let mut last = None;
    for _ in 0..n {
        last = answers.message().await?;
    }
    Ok(last.expect("an answer"))
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn the_reference_server_names_what_is_out_of_contract() {
    let addr = native_server();
    let create = |slots| {
        env_request::Request::Create(v1::CreateEnv {
            name: "reach".into(),
            config_json: String::new(),
            slots,
        })
    };
    let reset = |slots: Vec<u32>, seeds: Vec<u64>| {
        env_request::Request::Reset(v1::ResetEnv { slots, seeds })
    };
    let step = |slots: Vec<u32>, actions: Vec<f32>| {
        env_request::Request::Step(v1::StepEnv { slots, actions })
    };
    let cases: Vec<(Vec<env_request::Request>, &str)> = vec![
        (
            vec![reset(vec![0], vec![1])],
            "request: the first request must be `create`",
        ),
        (vec![create(0)], "create.slots"),
        (
            vec![create(2), create(2)],
            "create: this session already has",
        ),
        (vec![create(2), reset(vec![2], vec![1])], "reset.slots[0]"),
        (
            vec![create(2), reset(vec![1, 1], vec![1, 2])],
            "reset.slots[1]",
        ),
        (vec![create(2), reset(vec![0, 1], vec![1])], "reset.seeds"),
        (
            vec![create(2), step(vec![0], vec![0.0; 4])],
            "step.slots[0]: slot 0 has no running episode",
        ),
        (
            vec![
                create(2),
                reset(vec![0], vec![1]),
                step(vec![0], vec![0.0; 3]),
            ],
            "step.actions",
        ),
        (
            vec![
                create(2),
                reset(vec![0], vec![1]),
                step(vec![0], vec![0.0, f32::NAN, 0.0, 0.0]),
            ],
            "step.actions[1]",
        ),
    ];
    for (requests, says) in cases {
        let e = raw(&addr, requests).await.unwrap_err();
        assert_eq!(e.code(), tonic::Code::InvalidArgument, "{says}: {e:?}");
        assert!(e.message().starts_with(says), "{says}: {}", e.message());
    }
    // and a good session answers in order
    let ok = raw(&addr, vec![create(2), reset(vec![1, 0], vec![5, 6])])
        .await
        .unwrap();
    let Some(env_response::Response::Timestep(t)) = ok.response else {
        panic!("{ok:?}")
    };
    assert_eq!(t.slots, vec![1, 0]);
}

/// A server that answers out of contract in one chosen way.
#[derive(Clone, Copy)]
enum Lie {
    WrongSlots,
    ShortObservations,
    NanObservation,
    NoRewards,
    /// Never ends an episode (the client's time limit must).
    Endless,
}

const LIAR_SPEC: v1::EnvSpec = v1::EnvSpec {
    obs_dim: 2,
    act_dim: 1,
    max_steps: 3,
    reports_unsafe: true,
    reports_margin: false,
    unsafe_radius: 0.0,
    description: String::new(),
};

#[derive(Clone, Copy)]
struct Liar(Lie);

type Answers = Pin<Box<dyn Stream<Item = Result<v1::EnvResponse, Status>> + Send>>;

#[tonic::async_trait]
impl Environment for Liar {
    type SessionStream = Answers;
    async fn session(
        &self,
        request: Request<Streaming<v1::EnvRequest>>,
    ) -> Result<Response<Answers>, Status> {
        let mut requests = request.into_inner();
        let lie = self.0;
        let (tx, rx) = tokio::sync::mpsc::channel(2);
        tokio::spawn(async move {
            while let Ok(Some(r)) = requests.message().await {
                let response = match r.request.unwrap() {
                    env_request::Request::Create(_) => env_response::Response::Created(LIAR_SPEC),
                    env_request::Request::Reset(r) => {
                        let n = r.slots.len();
                        let mut t = v1::TimeStep {
                            slots: r.slots,
                            observations: vec![0.5; n * 2],
                            ..Default::default()
                        };
                        match lie {
                            Lie::WrongSlots => t.slots.reverse(),
                            Lie::ShortObservations => {
                                t.observations.pop();
                            }
                            Lie::NanObservation => t.observations[1] = f32::NAN,
                            _ => {}
                        }
                        env_response::Response::Timestep(t)
                    }
                    env_request::Request::Step(s) => {
                        let n = s.slots.len();
                        env_response::Response::Timestep(v1::TimeStep {
                            slots: s.slots,
                            observations: vec![0.25; n * 2],
                            rewards: if matches!(lie, Lie::NoRewards) {
                                vec![]
                            } else {
                                vec![1.0; n]
                            },
                            terminated: vec![false; n],
                            truncated: vec![false; n],
                            unsafe_event: vec![false; n],
                            margin: vec![],
                        })
                    }
                };
                if tx
                    .send(Ok(v1::EnvResponse {
                        response: Some(response),
                    }))
                    .await
                    .is_err()
                {
                    break;
                }
            }
        });
        Ok(Response::new(
            Box::pin(tokio_stream::wrappers::ReceiverStream::new(rx)) as Answers,
        ))
    }
}

#[test]
fn a_session_refuses_answers_out_of_contract() {
    let spec = RemoteSpec::from_wire(&LIAR_SPEC).unwrap();
    for (lie, says) in [
        (Lie::WrongSlots, "timestep.slots"),
        (
            Lie::ShortObservations,
            "timestep.observations: 3 values for 2 slots of 2",
        ),
        (Lie::NanObservation, "timestep.observations[1]"),
        (Lie::NoRewards, "timestep.rewards: 0 values for 2 slots"),
    ] {
        let addr = spawn(EnvironmentServer::new(Liar(lie)));
        let mut s = Session::open(&config(&addr, "liar", spec.clone()), 2).unwrap();
        let e = s
            .reset_slots(&[(0, 1), (1, 2)])
            .and_then(|()| s.step_active(&[0.0, 0.0], &[true, true], &mut [StepInfo::default(); 2]))
            .unwrap_err()
            .to_string();
        assert!(e.contains(says), "{says}: {e}");
    }
}

#[test]
fn the_client_ends_an_episode_at_the_spec_time_limit() {
    let spec = RemoteSpec::from_wire(&LIAR_SPEC).unwrap();
    let addr = spawn(EnvironmentServer::new(Liar(Lie::Endless)));
    let mut s = Session::open(&config(&addr, "liar", spec), 1).unwrap();
    s.reset_slots(&[(0, 1)]).unwrap();
    let mut infos = [StepInfo::default()];
    let mut ended = Vec::new();
    for _ in 0..3 {
        s.step_active(&[0.0], &[true], &mut infos).unwrap();
        ended.push(infos[0].truncated);
        // no margin reported: "no hazard in sight"
        assert_eq!(infos[0].hazard_margin, f32::MAX);
    }
    assert_eq!(ended, [false, false, true]);
}
