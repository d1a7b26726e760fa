//! TLS and bearer tokens across the services: a job runs end to end over TLS with the API
//! token at the front door and the internal token between the services; a missing or wrong
//! token is UNAUTHENTICATED, the API token cannot pose as an actor (nor the internal token as
//! a job client), a plaintext client cannot talk to a TLS server, and health stays open for
//! probes.

use std::path::{Path, PathBuf};
use std::time::Duration;

use rci_e2e::*;
use rci_proto::v1;
use rci_proto::v1::actor_registry_client::ActorRegistryClient;
use rci_proto::v1::coordinator_client::CoordinatorClient;
use rci_proto::v1::redistributor_client::RedistributorClient;
use rci_service::{Audience, Security};
use tonic::Code;

const API: &str = "api-secret-1";
const INTERNAL: &str = "internal-secret-2";

/// A CA and a server certificate for 127.0.0.1 and localhost, as PEM files.
fn pki(dir: &Path) -> (PathBuf, PathBuf, PathBuf) {
    use rcgen::{BasicConstraints, CertificateParams, CertifiedIssuer, IsCa, KeyPair};
    let mut ca_params = CertificateParams::new(Vec::<String>::new()).unwrap();
    ca_params.is_ca = IsCa::Ca(BasicConstraints::Unconstrained);
    let ca = CertifiedIssuer::self_signed(ca_params, KeyPair::generate().unwrap()).unwrap();
    let key = KeyPair::generate().unwrap();
    let cert = CertificateParams::new(vec!["127.0.0.1".to_string(), "localhost".to_string()])
        .unwrap()
        .signed_by(&key, &ca)
        .unwrap();
    let paths = (
        dir.join("ca.pem"),
        dir.join("cert.pem"),
        dir.join("key.pem"),
    );
    std::fs::write(&paths.0, ca.pem()).unwrap();
    std::fs::write(&paths.1, cert.pem()).unwrap();
    std::fs::write(&paths.2, key.serialize_pem()).unwrap();
    paths
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn tls_and_tokens_guard_every_service() {
    let dir = tempfile::tempdir().unwrap();
    let (ca, cert, key) = pki(dir.path());
    let tls = |c: &mut Option<PathBuf>, k: &mut Option<PathBuf>, a: &mut Option<PathBuf>| {
        *c = Some(cert.clone());
        *k = Some(key.clone());
        *a = Some(ca.clone());
    };
    let mut rc = rci_redistributor::RedistributorConfig {
        spool_dir: dir.path().join("spool"),
        grace_s: 5.0,
        internal_token: Some(INTERNAL.into()),
        ..Default::default()
    };
    tls(&mut rc.tls_cert, &mut rc.tls_key, &mut rc.tls_ca);
    let red = rci_cluster::redistributor(rc).await.unwrap();
    let mut cc = rci_coordinator::CoordinatorConfig {
        data_dir: dir.path().join("coord"),
        redistributor: red.uri(),
        shard_episodes: 16,
        poll_ms: 50,
        grace_s: 5.0,
        api_token: Some(API.into()),
        internal_token: Some(INTERNAL.into()),
        ..Default::default()
    };
    tls(&mut cc.tls_cert, &mut cc.tls_key, &mut cc.tls_ca);
    let coord = rci_cluster::coordinator(cc).await.unwrap();
    let mut ac = rci_actor::ActorConfig {
        coordinator: coord.uri(),
        redistributor: red.uri(),
        name: "a".into(),
        threads: 1,
        poll_ms: 50,
        grace_s: 5.0,
        internal_token: Some(INTERNAL.into()),
        ..Default::default()
    };
    tls(&mut ac.tls_cert, &mut ac.tls_key, &mut ac.tls_ca);
    let actor = rci_cluster::actor(ac).await.unwrap();

    // A client as `rci job` is one: TLS against the CA, a token for the audience.
    let client = |token: Option<&str>, audience: Audience| {
        let sec = Security {
            tls_ca: Some(ca.clone()),
            api_token: token.map(str::to_string),
            internal_token: token.map(str::to_string),
            ..Default::default()
        };
        let addr = coord.uri();
        async move {
            let ch = sec.endpoint(&addr).unwrap().connect().await.unwrap();
            sec.authorize(ch, audience).unwrap()
        }
    };

    // The job runs end to end: the actor leases, rolls out and uploads over TLS with the
    // internal token, the coordinator assembles through the redistributor the same way.
    let mut c = CoordinatorClient::new(client(Some(API), Audience::Api).await);
    let job = c
        .submit_job(v1::SubmitJobRequest {
            generate: Some(reach_spec(48, 3, 0)),
            cost_method: "sparse".into(),
            ..Default::default()
        })
        .await
        .unwrap()
        .into_inner();
    let deadline = std::time::Instant::now() + Duration::from_secs(120);
    let done = loop {
        let j = c
            .get_job(v1::GetJobRequest {
                job_id: job.job_id.clone(),
            })
            .await
            .unwrap()
            .into_inner();
        if j.state() != v1::JobState::Queued && j.state() != v1::JobState::Running {
            break j;
        }
        assert!(std::time::Instant::now() < deadline, "job not done: {j:?}");
        tokio::time::sleep(Duration::from_millis(100)).await;
    };
    assert_eq!(done.state(), v1::JobState::Succeeded, "{done:?}");
    let (batch, _) = rci_data::read_dataset(Path::new(&done.output_path)).unwrap();
    assert_eq!(batch.num_episodes(), 48);

    // Wrong, missing, or the other audience's token: UNAUTHENTICATED, naming why.
    let list = v1::ListJobsRequest::default();
    for (token, why) in [
        (None, "missing"),
        (Some("guess"), "invalid"),
        (Some(INTERNAL), "invalid"),
    ] {
        let mut c = CoordinatorClient::new(client(token, Audience::Api).await);
        let e = c.list_jobs(list).await.unwrap_err();
        assert_eq!(e.code(), Code::Unauthenticated, "{token:?}: {e:?}");
        assert!(e.message().starts_with(why), "{token:?}: {}", e.message());
    }
    // A job client cannot pose as an actor, on the coordinator or the redistributor.
    let mut r = ActorRegistryClient::new(client(Some(API), Audience::Internal).await);
    let e = r
        .register(v1::RegisterRequest {
            name: "impostor".into(),
            threads: 1,
        })
        .await
        .unwrap_err();
    assert_eq!(e.code(), Code::Unauthenticated, "{e:?}");
    let sec = Security {
        tls_ca: Some(ca.clone()),
        internal_token: Some(API.into()),
        ..Default::default()
    };
    let ch = sec.connect(&red.uri(), Audience::Internal).await.unwrap();
    let e = RedistributorClient::new(ch)
        .release_job(v1::ReleaseJobRequest {
            job_id: job.job_id.clone(),
        })
        .await
        .unwrap_err();
    assert_eq!(e.code(), Code::Unauthenticated, "{e:?}");

    // Health stays open to probes (over TLS, no token).
    let ch = Security {
        tls_ca: Some(ca.clone()),
        ..Default::default()
    }
    .connect(&coord.uri(), Audience::Open)
    .await
    .unwrap();
    let h = tonic_health::pb::health_client::HealthClient::new(ch)
        .check(tonic_health::pb::HealthCheckRequest::default())
        .await
        .unwrap()
        .into_inner();
    assert_eq!(
        h.status(),
        tonic_health::pb::health_check_response::ServingStatus::Serving
    );

    // A plaintext client gets no answer from a TLS server.
    let plain = tonic::transport::Endpoint::from_shared(coord.uri())
        .unwrap()
        .connect_timeout(Duration::from_secs(2))
        .connect()
        .await;
    if let Ok(ch) = plain {
        let r = CoordinatorClient::new(ch).list_jobs(list).await;
        assert!(r.is_err(), "a plaintext call to a TLS server answered");
    }

    actor.stop().await;
    coord.stop().await;
    red.stop().await;
}

/// Bad TLS or token settings stop a service at start-up, naming the setting.
#[tokio::test]
async fn bad_security_settings_are_refused_at_start() {
    let dir = tempfile::tempdir().unwrap();
    let listener = tokio::net::TcpListener::bind("127.0.0.1:0").await.unwrap();
    let cfg = rci_redistributor::RedistributorConfig {
        spool_dir: dir.path().join("spool"),
        tls_cert: Some(dir.path().join("missing.pem")),
        ..Default::default()
    };
    let e = rci_redistributor::serve(listener, cfg, async {})
        .await
        .unwrap_err();
    assert!(e.to_string().contains("tls_key"), "{e}");
    let listener = tokio::net::TcpListener::bind("127.0.0.1:0").await.unwrap();
    let cfg = rci_coordinator::CoordinatorConfig {
        data_dir: dir.path().join("c"),
        tls_ca: Some(dir.path().join("nope.pem")),
        ..Default::default()
    };
    let e = rci_coordinator::serve(listener, cfg, async {})
        .await
        .unwrap_err();
    assert!(e.to_string().contains("tls_ca"), "{e}");
}
