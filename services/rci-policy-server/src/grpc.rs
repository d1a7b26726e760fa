//! `rci.v1.Policy` over the [`PolicyBatcher`]: validation at the door, then the queue.

use rci_proto::FieldError;
use rci_proto::v1::{self, policy_server::Policy};
use tonic::{Request, Response, Status};

use crate::{MAX_ROWS, PolicyBatcher};

/// The service the learner and `rci policy serve` mount.
#[derive(Debug, Clone)]
pub struct PolicyService {
    pub(crate) batcher: PolicyBatcher,
}

impl PolicyService {
    /// The run a request names: a file-safe id, or empty for the server's one policy.
    fn resolve(&self, run_id: &str) -> Result<String, Status> {
        if !run_id.is_empty() {
            rci_service::file_safe_id("run_id", run_id, 64)?;
        }
        Ok(self.batcher.resolve(run_id)?)
    }
}

#[tonic::async_trait]
impl Policy for PolicyService {
    async fn act(&self, req: Request<v1::ActRequest>) -> Result<Response<v1::ActResponse>, Status> {
        let r = req.into_inner();
        let run = self.resolve(&r.run_id)?;
        if r.rows == 0 || r.rows > MAX_ROWS {
            return Err(
                FieldError::new("rows", format!("{} is outside 1..={MAX_ROWS}", r.rows)).into(),
            );
        }
        if !r.observations.len().is_multiple_of(r.rows as usize) {
            return Err(FieldError::new(
                "observations",
                format!(
                    "holds {} floats, not a multiple of rows = {}",
                    r.observations.len(),
                    r.rows
                ),
            )
            .into());
        }
        if let Some(i) = r.observations.iter().position(|x| !x.is_finite()) {
            return Err(FieldError::new(format!("observations[{i}]"), "is not finite").into());
        }
        let out = self
            .batcher
            .act(run, r.observations, r.rows as usize, r.deterministic)
            .await?;
        Ok(Response::new(out))
    }

    async fn describe(
        &self,
        req: Request<v1::DescribeRequest>,
    ) -> Result<Response<v1::PolicyInfo>, Status> {
        let run = self.resolve(&req.into_inner().run_id)?;
        Ok(Response::new(self.batcher.describe(run).await?))
    }
}
