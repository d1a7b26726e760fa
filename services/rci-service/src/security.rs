//! Optional TLS on every server and client, and bearer tokens: one for the client-facing
//! APIs (`rci.v1.Coordinator`, `rci.v1.Policy`), another for the internal calls between the
//! services (`ActorRegistry`, `Redistributor`, `Learner`, `Actor`), so that a job client
//! holding the API token cannot pose as an actor, and an actor's token cannot submit jobs.
//! Health and reflection stay open (probes), as does `rci.v1.Environment`, which users serve
//! themselves.
//!
//! Everything is off until configured: no certificate = plaintext, no token = no check. A
//! server with a certificate accepts only TLS; a client with a CA bundle connects only with
//! TLS and verifies the server against it (rustls, ring).

use std::future::Future;
use std::path::{Path, PathBuf};
use std::pin::Pin;
use std::sync::Arc;
use std::task::{Context, Poll};

use serde::{Deserialize, Serialize};
use tonic::metadata::{Ascii, MetadataValue};
use tonic::service::interceptor::InterceptedService;
use tonic::transport::{
    Certificate, Channel, ClientTlsConfig, Endpoint, Identity, ServerTlsConfig,
};

/// A service's TLS files and tokens, as its config holds them.
#[derive(Debug, Clone, Default, PartialEq, Eq, Serialize, Deserialize)]
pub struct Security {
    /// PEM certificate chain this service's server presents; with `tls_key`, TLS only.
    pub tls_cert: Option<PathBuf>,
    /// PEM private key of `tls_cert`.
    pub tls_key: Option<PathBuf>,
    /// PEM CA bundle the services this one calls are verified against; set = its clients
    /// speak TLS.
    pub tls_ca: Option<PathBuf>,
    /// Token the client-facing APIs require (`authorization: Bearer <token>`).
    pub api_token: Option<String>,
    /// Token the internal calls require and carry.
    pub internal_token: Option<String>,
}

/// Which token a call needs.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Audience {
    /// Job clients and policy callers.
    Api,
    /// The services among themselves.
    Internal,
    /// Health, reflection, and the user-served environment protocol.
    Open,
}

/// The audience of a gRPC method path (`/package.Service/Method`).
pub fn audience(path: &str) -> Audience {
    let service = path.trim_start_matches('/').split('/').next().unwrap_or("");
    match service {
        "rci.v1.Coordinator" | "rci.v1.Policy" => Audience::Api,
        "rci.v1.Environment" => Audience::Open,
        s if s.starts_with("grpc.health.") || s.starts_with("grpc.reflection.") => Audience::Open,
        _ => Audience::Internal,
    }
}

#[derive(Debug, thiserror::Error)]
pub enum SecurityError {
    #[error("{field} {path}: {source}")]
    Read {
        field: &'static str,
        path: PathBuf,
        source: std::io::Error,
    },
    #[error("tls_cert and tls_key go together: {0} is set without the other")]
    HalfPair(&'static str),
    #[error("{0} is empty or not a valid header value")]
    BadToken(&'static str),
    #[error("address {0}: {1}")]
    Address(String, String),
    #[error("TLS: {0}")]
    Tls(#[from] tonic::transport::Error),
}

fn read(field: &'static str, path: &Path) -> Result<Vec<u8>, SecurityError> {
    std::fs::read(path).map_err(|source| SecurityError::Read {
        field,
        path: path.to_path_buf(),
        source,
    })
}

fn bearer(field: &'static str, token: &Option<String>) -> Result<Option<Arc<str>>, SecurityError> {
    match token {
        None => Ok(None),
        Some(t) if t.is_empty() || MetadataValue::<Ascii>::try_from(t.as_str()).is_err() => {
            Err(SecurityError::BadToken(field))
        }
        Some(t) => Ok(Some(format!("Bearer {t}").into())),
    }
}

impl Security {
    /// Check what can be checked before serving: both halves of the pair, readable files,
    /// usable tokens.
    pub fn validate(&self) -> Result<(), SecurityError> {
        match (&self.tls_cert, &self.tls_key) {
            (Some(_), None) => return Err(SecurityError::HalfPair("tls_cert")),
            (None, Some(_)) => return Err(SecurityError::HalfPair("tls_key")),
            _ => {}
        }
        for (field, path) in [
            ("tls_cert", &self.tls_cert),
            ("tls_key", &self.tls_key),
            ("tls_ca", &self.tls_ca),
        ] {
            if let Some(p) = path {
                read(field, p)?;
            }
        }
        bearer("api_token", &self.api_token)?;
        bearer("internal_token", &self.internal_token)?;
        Ok(())
    }

    /// The server builder of [`crate::server`], with TLS and the token checks configured.
    pub fn server(&self) -> Result<tonic::transport::Server<crate::ServerLayers>, SecurityError> {
        self.validate()?;
        let auth = AuthLayer {
            api: bearer("api_token", &self.api_token)?,
            internal: bearer("internal_token", &self.internal_token)?,
        };
        let mut builder = tonic::transport::Server::builder();
        if let (Some(cert), Some(key)) = (&self.tls_cert, &self.tls_key) {
            let identity = Identity::from_pem(read("tls_cert", cert)?, read("tls_key", key)?);
            builder = builder.tls_config(ServerTlsConfig::new().identity(identity))?;
        }
        Ok(builder.layer(auth).layer(crate::oversize::OversizeLayer))
    }

    /// Whether servers speak TLS (and clients of this service must).
    pub fn serves_tls(&self) -> bool {
        self.tls_cert.is_some()
    }

    /// An endpoint for `address` (`host:port` or a URI): `https` and verified against
    /// `tls_ca` when that is set, plaintext `http` otherwise.
    pub fn endpoint(&self, address: &str) -> Result<Endpoint, SecurityError> {
        let bad = |e: String| SecurityError::Address(address.to_string(), e);
        let uri = crate::endpoint_uri(address);
        let Some(ca) = &self.tls_ca else {
            return Endpoint::from_shared(uri).map_err(|e| bad(e.to_string()));
        };
        let uri = match uri.strip_prefix("http://") {
            Some(rest) => format!("https://{rest}"),
            None => uri,
        };
        let endpoint = Endpoint::from_shared(uri).map_err(|e| bad(e.to_string()))?;
        let tls = ClientTlsConfig::new().ca_certificate(Certificate::from_pem(read("tls_ca", ca)?));
        Ok(endpoint.tls_config(tls)?)
    }

    /// A connected channel to `address` that carries `audience`'s token on every call.
    pub async fn connect(
        &self,
        address: &str,
        audience: Audience,
    ) -> Result<AuthChannel, SecurityError> {
        let channel = self.endpoint(address)?.connect().await?;
        self.authorize(channel, audience)
    }

    /// `channel` with `audience`'s token on every call.
    pub fn authorize(
        &self,
        channel: Channel,
        audience: Audience,
    ) -> Result<AuthChannel, SecurityError> {
        let token = match audience {
            Audience::Api => bearer("api_token", &self.api_token)?,
            Audience::Internal => bearer("internal_token", &self.internal_token)?,
            Audience::Open => None,
        };
        let value =
            token.map(|t| MetadataValue::<Ascii>::try_from(&*t).expect("checked by bearer"));
        Ok(InterceptedService::new(channel, Bearer(value)))
    }
}

/// A channel whose calls carry a bearer token (or none).
pub type AuthChannel = InterceptedService<Channel, Bearer>;

/// Adds `authorization: Bearer <token>` to every request (nothing when there is no token).
#[derive(Debug, Clone)]
pub struct Bearer(Option<MetadataValue<Ascii>>);

impl tonic::service::Interceptor for Bearer {
    fn call(&mut self, mut req: tonic::Request<()>) -> Result<tonic::Request<()>, tonic::Status> {
        if let Some(v) = &self.0 {
            req.metadata_mut().insert("authorization", v.clone());
        }
        Ok(req)
    }
}

/// The server side of the tokens: a request whose method needs a token that is configured
/// gets UNAUTHENTICATED unless it carries exactly that token.
#[derive(Debug, Clone, Default)]
pub struct AuthLayer {
    api: Option<Arc<str>>,
    internal: Option<Arc<str>>,
}

impl<S> tower_layer::Layer<S> for AuthLayer {
    type Service = Auth<S>;

    fn layer(&self, inner: S) -> Auth<S> {
        Auth {
            inner,
            keys: self.clone(),
        }
    }
}

#[derive(Debug, Clone)]
pub struct Auth<S> {
    inner: S,
    keys: AuthLayer,
}

/// Equal bytes, in time that depends only on the lengths (a token is not leaked by timing).
fn same(a: &[u8], b: &[u8]) -> bool {
    a.len() == b.len() && a.iter().zip(b).fold(0u8, |acc, (x, y)| acc | (x ^ y)) == 0
}

impl AuthLayer {
    /// Why `req` may not pass, if it may not.
    fn refusal<B>(&self, req: &http::Request<B>) -> Option<&'static str> {
        let want = match audience(req.uri().path()) {
            Audience::Api => self.api.as_deref(),
            Audience::Internal => self.internal.as_deref(),
            Audience::Open => None,
        }?;
        match req.headers().get(http::header::AUTHORIZATION) {
            None => Some("missing bearer token (authorization: Bearer <token>)"),
            Some(got) if same(got.as_bytes(), want.as_bytes()) => None,
            Some(_) => Some("invalid bearer token for this service"),
        }
    }
}

impl<S, Req, Body> tower_service::Service<http::Request<Req>> for Auth<S>
where
    S: tower_service::Service<http::Request<Req>, Response = http::Response<Body>>,
    S::Future: Send + 'static,
    Body: Default + Send + 'static,
    S::Error: Send + 'static,
{
    type Response = S::Response;
    type Error = S::Error;
    type Future = Pin<Box<dyn Future<Output = Result<Self::Response, Self::Error>> + Send>>;

    fn poll_ready(&mut self, cx: &mut Context<'_>) -> Poll<Result<(), Self::Error>> {
        self.inner.poll_ready(cx)
    }

    fn call(&mut self, req: http::Request<Req>) -> Self::Future {
        if let Some(why) = self.keys.refusal(&req) {
            tracing::warn!(path = req.uri().path(), reason = why, "request refused");
            let res = tonic::Status::unauthenticated(why).into_http();
            return Box::pin(async move { Ok(res) });
        }
        Box::pin(self.inner.call(req))
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn audiences_by_service() {
        for (path, want) in [
            ("/rci.v1.Coordinator/SubmitJob", Audience::Api),
            ("/rci.v1.Policy/Act", Audience::Api),
            ("/rci.v1.ActorRegistry/PullWork", Audience::Internal),
            ("/rci.v1.Redistributor/PutShard", Audience::Internal),
            ("/rci.v1.Learner/Train", Audience::Internal),
            ("/grpc.health.v1.Health/Check", Audience::Open),
            (
                "/grpc.reflection.v1.ServerReflection/ServerReflectionInfo",
                Audience::Open,
            ),
            ("/rci.v1.Environment/Session", Audience::Open),
            ("/anything.Else/Call", Audience::Internal),
        ] {
            assert_eq!(audience(path), want, "{path}");
        }
    }

    #[test]
    fn tokens_are_checked_by_audience() {
        let keys = AuthLayer {
            api: Some("Bearer a".into()),
            internal: Some("Bearer i".into()),
        };
        let req = |path: &str, token: Option<&str>| {
            let mut b = http::Request::builder().uri(format!("http://x{path}"));
            if let Some(t) = token {
                b = b.header("authorization", t);
            }
            b.body(()).unwrap()
        };
        let api = "/rci.v1.Coordinator/SubmitJob";
        let internal = "/rci.v1.ActorRegistry/PullWork";
        assert_eq!(keys.refusal(&req(api, Some("Bearer a"))), None);
        assert!(
            keys.refusal(&req(api, None))
                .unwrap()
                .starts_with("missing")
        );
        assert!(
            keys.refusal(&req(api, Some("Bearer i")))
                .unwrap()
                .starts_with("invalid")
        );
        assert!(keys.refusal(&req(internal, Some("Bearer a"))).is_some());
        assert_eq!(keys.refusal(&req(internal, Some("Bearer i"))), None);
        assert_eq!(
            keys.refusal(&req("/grpc.health.v1.Health/Check", None)),
            None
        );
        assert_eq!(AuthLayer::default().refusal(&req(api, None)), None);
    }

    #[test]
    fn a_half_pair_or_a_bad_token_is_refused_by_name() {
        let s = Security {
            tls_cert: Some("c.pem".into()),
            ..Default::default()
        };
        assert!(matches!(
            s.validate(),
            Err(SecurityError::HalfPair("tls_cert"))
        ));
        let s = Security {
            api_token: Some("bad\ntoken".into()),
            ..Default::default()
        };
        assert!(matches!(
            s.validate(),
            Err(SecurityError::BadToken("api_token"))
        ));
        let s = Security {
            tls_ca: Some("/nonexistent/ca.pem".into()),
            ..Default::default()
        };
        assert!(matches!(
            s.validate(),
            Err(SecurityError::Read {
                field: "tls_ca",
                ..
            })
        ));
    }
}
