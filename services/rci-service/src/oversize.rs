//! Over-size messages answer RESOURCE_EXHAUSTED, the gRPC convention for a message larger
//! than the receiver accepts. tonic's codec reports them as OUT_OF_RANGE ("decoded message
//! length too large"), and it does so before any handler runs, so the one place to fix the
//! code is a layer over the server's responses.

use std::future::Future;
use std::pin::Pin;
use std::task::{Context, Poll};

use http::{HeaderMap, HeaderValue};

/// The layer every service's server is built with: `Server::builder().layer(OversizeLayer)`.
#[derive(Debug, Clone, Copy, Default)]
pub struct OversizeLayer;

impl<S> tower_layer::Layer<S> for OversizeLayer {
    type Service = Oversize<S>;

    fn layer(&self, inner: S) -> Oversize<S> {
        Oversize(inner)
    }
}

/// The service [`OversizeLayer`] wraps around the routes.
#[derive(Debug, Clone)]
pub struct Oversize<S>(S);

impl<S, Req, Body> tower_service::Service<http::Request<Req>> for Oversize<S>
where
    S: tower_service::Service<http::Request<Req>, Response = http::Response<Body>>,
    S::Future: Send + 'static,
{
    type Response = S::Response;
    type Error = S::Error;
    type Future = Pin<Box<dyn Future<Output = Result<Self::Response, Self::Error>> + Send>>;

    fn poll_ready(&mut self, cx: &mut Context<'_>) -> Poll<Result<(), Self::Error>> {
        self.0.poll_ready(cx)
    }

    fn call(&mut self, req: http::Request<Req>) -> Self::Future {
        let fut = self.0.call(req);
        Box::pin(async move {
            let mut res = fut.await?;
            remap_oversize(res.headers_mut());
            Ok(res)
        })
    }
}

/// tonic's codec status for a message over the limit (its `grpc-message` is
/// percent-encoded, spaces as `%20`).
const OVERSIZE: &str = "message length too large";

/// A trailers-only OUT_OF_RANGE answer whose message is tonic's over-size one becomes
/// RESOURCE_EXHAUSTED; everything else (a handler's own OUT_OF_RANGE included) is untouched.
pub fn remap_oversize(headers: &mut HeaderMap) {
    let out_of_range = headers
        .get("grpc-status")
        .is_some_and(|v| v.as_bytes() == b"11");
    let oversize = headers
        .get("grpc-message")
        .and_then(|m| m.to_str().ok())
        .is_some_and(|m| m.replace("%20", " ").contains(OVERSIZE));
    if out_of_range && oversize {
        headers.insert("grpc-status", HeaderValue::from_static("8"));
    }
}

/// The same for a status a client got: tonic's client-side codec also says OUT_OF_RANGE when
/// a message it sends or receives is over its limit.
pub fn oversize_is_resource_exhausted(status: tonic::Status) -> tonic::Status {
    if status.code() == tonic::Code::OutOfRange && status.message().contains(OVERSIZE) {
        tonic::Status::resource_exhausted(status.message().to_string())
    } else {
        status
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn headers(status: &'static str, message: &'static str) -> HeaderMap {
        let mut h = HeaderMap::new();
        h.insert("grpc-status", HeaderValue::from_static(status));
        h.insert("grpc-message", HeaderValue::from_static(message));
        h
    }

    #[test]
    fn only_the_codecs_oversize_answer_is_remapped() {
        let mut h = headers(
            "11",
            "Error,%20decoded%20message%20length%20too%20large:%20found%2070%20bytes",
        );
        remap_oversize(&mut h);
        assert_eq!(h["grpc-status"], "8");
        // a handler's own OUT_OF_RANGE, and other codes, stay
        for (code, msg) in [("11", "step%2099%20is%20past%20the%20end"), ("3", OVERSIZE)] {
            let mut h = headers(code, msg);
            remap_oversize(&mut h);
            assert_eq!(h["grpc-status"], code);
        }
        let s = oversize_is_resource_exhausted(tonic::Status::out_of_range(
            "Error, encoded message length too large: found 9 bytes, the limit is: 4 bytes",
        ));
        assert_eq!(s.code(), tonic::Code::ResourceExhausted);
        let s = oversize_is_resource_exhausted(tonic::Status::out_of_range("past the end"));
        assert_eq!(s.code(), tonic::Code::OutOfRange);
    }
}
