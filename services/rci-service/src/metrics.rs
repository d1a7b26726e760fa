//! Prometheus metrics on their own HTTP port (`metrics_listen`, `RCI_METRICS_LISTEN`), for
//! the ops teams' dashboards; the tracing logs stay the record of what happened.
//!
//! The `prometheus` crate (tikv's), without its protobuf encoder: an explicit registry
//! and typed metrics, the text exposition format, no global recorder. OpenTelemetry
//! metrics would need its Prometheus exporter, which is unmaintained, or an OTLP collector
//! in between; the services already export spans over OTLP when asked.
//!
//! Values that live elsewhere (the [`Meter`]'s atomics, the job store's counts) are read
//! at scrape time by refreshers, so there is one source for each number and nothing to keep
//! in step. Every series carries the label `service`.

use std::sync::{Arc, Mutex};

use prometheus::{Encoder, IntCounter, IntGaugeVec, Opts, Registry, TextEncoder};
use tokio::io::{AsyncReadExt, AsyncWriteExt};
use tokio::net::TcpListener;

use crate::Meter;

type Refresh = Box<dyn Fn() + Send + Sync>;

/// One service's registry and the refreshers run before each scrape.
pub struct Metrics {
    registry: Registry,
    refresh: Mutex<Vec<Refresh>>,
}

impl std::fmt::Debug for Metrics {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("Metrics").finish_non_exhaustive()
    }
}

/// What can go wrong setting metrics up.
#[derive(Debug, thiserror::Error)]
pub enum MetricError {
    /// A definition the registry refused (a duplicate name, a bad label).
    #[error("metric {name}: {source}")]
    Define {
        name: String,
        source: prometheus::Error,
    },
    /// The `/metrics` address could not be bound.
    #[error("metrics endpoint {addr}: {source}")]
    Listen {
        addr: String,
        source: std::io::Error,
    },
}

impl Metrics {
    /// A registry whose series all carry `service="<service>"`.
    pub fn new(service: &str) -> Arc<Self> {
        let labels = [("service".to_string(), service.to_string())].into();
        Arc::new(Self {
            registry: Registry::new_custom(Some("rci".into()), Some(labels))
                .expect("a valid prefix and label"),
            refresh: Mutex::new(Vec::new()),
        })
    }

    /// A counter `rci_<name>`.
    pub fn counter(&self, name: &str, help: &str) -> Result<IntCounter, MetricError> {
        let c = IntCounter::new(name, help).map_err(|e| err(name, e))?;
        self.registry
            .register(Box::new(c.clone()))
            .map_err(|e| err(name, e))?;
        Ok(c)
    }

    /// A counter family `rci_<name>{labels...}`.
    pub fn counters(
        &self,
        name: &str,
        help: &str,
        labels: &[&str],
    ) -> Result<prometheus::IntCounterVec, MetricError> {
        let c = prometheus::IntCounterVec::new(Opts::new(name, help), labels)
            .map_err(|e| err(name, e))?;
        self.registry
            .register(Box::new(c.clone()))
            .map_err(|e| err(name, e))?;
        Ok(c)
    }

    /// A gauge family `rci_<name>{labels...}`.
    pub fn gauges(
        &self,
        name: &str,
        help: &str,
        labels: &[&str],
    ) -> Result<IntGaugeVec, MetricError> {
        let g = IntGaugeVec::new(Opts::new(name, help), labels).map_err(|e| err(name, e))?;
        self.registry
            .register(Box::new(g.clone()))
            .map_err(|e| err(name, e))?;
        Ok(g)
    }

    /// A histogram `rci_<name>` with these bucket upper bounds.
    pub fn histogram(
        &self,
        name: &str,
        help: &str,
        buckets: Vec<f64>,
    ) -> Result<prometheus::Histogram, MetricError> {
        let h = prometheus::Histogram::with_opts(
            prometheus::HistogramOpts::new(name, help).buckets(buckets),
        )
        .map_err(|e| err(name, e))?;
        self.registry
            .register(Box::new(h.clone()))
            .map_err(|e| err(name, e))?;
        Ok(h)
    }

    /// Run `f` before every scrape (to copy values kept elsewhere into gauges).
    pub fn on_scrape(&self, f: impl Fn() + Send + Sync + 'static) {
        self.refresh
            .lock()
            .unwrap_or_else(|p| p.into_inner())
            .push(Box::new(f));
    }

    /// Export the [`Meter`]'s throughput totals as counters (`rci_env_steps_total`, ...).
    pub fn meter(&self, meter: &Arc<Meter>) -> Result<(), MetricError> {
        use std::sync::atomic::Ordering::Relaxed;
        let pairs = [
            ("env_steps_total", "Environment steps rolled out (actors)"),
            (
                "trajectories_total",
                "Trajectories rolled out and labeled (actors) or stored (redistributor)",
            ),
            (
                "redistributed_total",
                "Trajectories given dense costs (redistributor)",
            ),
            (
                "shards_total",
                "Shards uploaded (actors) or stored (redistributor)",
            ),
            ("grpc_bytes_total", "Bulk payload bytes that crossed gRPC"),
            (
                "shm_bytes_total",
                "Bulk payload bytes that crossed iceoryx2 shared memory",
            ),
        ];
        let mut counters = Vec::new();
        for (name, help) in pairs {
            counters.push(self.counter(name, help)?);
        }
        let m = meter.clone();
        self.on_scrape(move || {
            let now = [
                &m.env_steps,
                &m.trajectories,
                &m.redistributed,
                &m.shards,
                &m.grpc_bytes,
                &m.shm_bytes,
            ]
            .map(|a| a.load(Relaxed));
            for (c, v) in counters.iter().zip(now) {
                let have = c.get();
                if v > have {
                    c.inc_by(v - have);
                }
            }
        });
        Ok(())
    }

    /// The text exposition of every metric, refreshed.
    pub fn render(&self) -> String {
        for f in self
            .refresh
            .lock()
            .unwrap_or_else(|p| p.into_inner())
            .iter()
        {
            f();
        }
        let mut buf = Vec::new();
        TextEncoder::new()
            .encode(&self.registry.gather(), &mut buf)
            .expect("text encoding into memory");
        String::from_utf8(buf).expect("the text format is UTF-8")
    }
}

fn err(name: &str, source: prometheus::Error) -> MetricError {
    MetricError::Define {
        name: name.into(),
        source,
    }
}

/// Answers `GET /metrics` on `listener` until the returned guard drops (with the
/// service's `serve` future). A tiny HTTP/1.1 responder, one request per connection: all a
/// Prometheus scrape needs, without a second web framework next to tonic.
pub fn spawn_endpoint(listener: TcpListener, metrics: Arc<Metrics>) -> Endpoint {
    tracing::info!(addr = ?listener.local_addr().ok(), "metrics endpoint");
    Endpoint(tokio::spawn(async move {
        loop {
            let Ok((mut sock, _)) = listener.accept().await else {
                continue;
            };
            let metrics = metrics.clone();
            tokio::spawn(async move {
                let mut head = Vec::with_capacity(512);
                let mut buf = [0u8; 512];
                // the request head, bounded: a scraper sends a few hundred bytes
                while !head.windows(4).any(|w| w == b"\r\n\r\n") && head.len() < 8192 {
                    match tokio::time::timeout(
                        std::time::Duration::from_secs(5),
                        sock.read(&mut buf),
                    )
                    .await
                    {
                        Ok(Ok(n)) if n > 0 => head.extend_from_slice(&buf[..n]),
                        _ => return,
                    }
                }
                let line = head.split(|&b| b == b'\n').next().unwrap_or_default();
                let line = String::from_utf8_lossy(line);
                let mut parts = line.split_whitespace();
                let (method, path) = (parts.next(), parts.next().unwrap_or(""));
                let (status, ctype, body) = match (method, path.split('?').next()) {
                    (Some("GET"), Some("/metrics")) => (
                        "200 OK",
                        "text/plain; version=0.0.4; charset=utf-8",
                        metrics.render(),
                    ),
                    _ => (
                        "404 Not Found",
                        "text/plain; charset=utf-8",
                        "only GET /metrics is served here\n".to_string(),
                    ),
                };
                let resp = format!(
                    "HTTP/1.1 {status}\r\ncontent-type: {ctype}\r\ncontent-length: {}\r\nconnection: close\r\n\r\n{body}",
                    body.len()
                );
                let _ = sock.write_all(resp.as_bytes()).await;
                let _ = sock.shutdown().await;
            });
        }
    }))
}

/// Stops the metrics endpoint when dropped.
#[derive(Debug)]
pub struct Endpoint(tokio::task::JoinHandle<()>);

impl Drop for Endpoint {
    fn drop(&mut self) {
        self.0.abort();
    }
}

/// Bind `addr` (when set) and serve `metrics` there; `None` when metrics are off.
pub async fn maybe_serve(
    addr: Option<&str>,
    metrics: &Arc<Metrics>,
) -> Result<Option<Endpoint>, MetricError> {
    let Some(addr) = addr.filter(|a| !a.is_empty()) else {
        return Ok(None);
    };
    let l = TcpListener::bind(addr)
        .await
        .map_err(|source| MetricError::Listen {
            addr: addr.into(),
            source,
        })?;
    Ok(Some(spawn_endpoint(l, metrics.clone())))
}

/// `rci_shm_bytes{kind="total"|"free"}`: the filesystem behind `/dev/shm`, which iceoryx2's
/// segments (and a stalled queue) fill. Registered only where `/dev/shm` exists.
pub fn watch_dev_shm(metrics: &Metrics) -> Result<(), MetricError> {
    fn usage() -> Option<(u64, u64)> {
        let st = rustix::fs::statvfs("/dev/shm").ok()?;
        Some((st.f_blocks * st.f_frsize, st.f_bavail * st.f_frsize))
    }
    if usage().is_none() {
        return Ok(());
    }
    let g = metrics.gauges(
        "shm_bytes",
        "The /dev/shm filesystem: total and free bytes",
        &["kind"],
    )?;
    metrics.on_scrape(move || {
        if let Some((total, free)) = usage() {
            g.with_label_values(&["total"]).set(total as i64);
            g.with_label_values(&["free"]).set(free as i64);
        }
    });
    Ok(())
}

#[cfg(test)]
mod tests {
    use super::*;

    #[tokio::test]
    async fn scrape_sees_the_meter_and_refreshed_gauges() {
        let m = Metrics::new("test");
        let meter = Arc::new(Meter::default());
        m.meter(&meter).unwrap();
        let g = m.gauges("jobs", "Jobs by state", &["state"]).unwrap();
        let g2 = g.clone();
        m.on_scrape(move || g2.with_label_values(&["queued"]).set(3));
        Meter::add(&meter.env_steps, 42);
        let l = TcpListener::bind("127.0.0.1:0").await.unwrap();
        let addr = l.local_addr().unwrap();
        let _ep = spawn_endpoint(l, m.clone());
        let get = |path: &'static str| async move {
            let mut s = tokio::net::TcpStream::connect(addr).await.unwrap();
            s.write_all(format!("GET {path} HTTP/1.1\r\nhost: x\r\n\r\n").as_bytes())
                .await
                .unwrap();
            let mut out = String::new();
            s.read_to_string(&mut out).await.unwrap();
            out
        };
        let body = get("/metrics").await;
        assert!(body.starts_with("HTTP/1.1 200"), "{body}");
        assert!(
            body.contains("rci_env_steps_total{service=\"test\"} 42"),
            "{body}"
        );
        assert!(
            body.contains("rci_jobs{state=\"queued\",service=\"test\"} 3"),
            "{body}"
        );
        // counters follow the meter, never double count
        Meter::add(&meter.env_steps, 8);
        assert!(
            get("/metrics")
                .await
                .contains("rci_env_steps_total{service=\"test\"} 50")
        );
        assert!(get("/nope").await.starts_with("HTTP/1.1 404"));
    }
}
