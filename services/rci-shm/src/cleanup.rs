//! Removal of shared-memory resources left behind by crashed processes.

use iceoryx2::node::{NodeCleanupFailure, NodeView};
use iceoryx2::prelude::*;

use crate::{ShmError, Svc, ice};

/// A dead node, as far as its details could be read.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct DeadNode {
    pub node_id: String,
    pub pid: Option<i32>,
    pub executable: Option<String>,
    pub name: Option<String>,
}

/// What [`cleanup_dead_nodes`] found.
#[derive(Debug, Clone, Default, PartialEq, Eq)]
pub struct CleanupReport {
    /// Dead nodes whose resources this call removed.
    pub cleaned: Vec<DeadNode>,
    /// Dead nodes it could not clean, with the reason.
    pub failed: Vec<(DeadNode, String)>,
    /// Live nodes seen.
    pub alive: usize,
}

/// List every iceoryx2 node on the host and remove the stale resources of the dead ones
/// (their process is gone); each removal is logged at `warn`, failures at `error`.
pub fn cleanup_dead_nodes() -> Result<CleanupReport, ShmError> {
    // Listing reads every node's files; one that another process removes at that moment fails
    // the whole listing, so try again a couple of times.
    let mut last = None;
    for _ in 0..3 {
        match sweep() {
            Ok(report) => return Ok(report),
            Err(e) => last = Some(e),
        }
        std::thread::sleep(std::time::Duration::from_millis(10));
    }
    Err(last.expect("three attempts"))
}

fn sweep() -> Result<CleanupReport, ShmError> {
    let mut report = CleanupReport::default();
    Node::<Svc>::list(Config::global_config(), |state| {
        match state {
            NodeState::Alive(_) => report.alive += 1,
            NodeState::Dead(view) => {
                let details = view.details().clone();
                let dead = DeadNode {
                    node_id: view.id().to_string(),
                    pid: details.as_ref().map(|d| d.process_id().value()),
                    executable: details.as_ref().map(|d| d.executable().to_string()),
                    name: details.as_ref().map(|d| d.name().to_string()),
                };
                match view.try_remove_stale_resources() {
                    Ok(()) => {
                        tracing::warn!(
                            node_id = %dead.node_id,
                            pid = ?dead.pid,
                            executable = ?dead.executable,
                            name = ?dead.name,
                            "removed stale shared-memory resources of a dead node"
                        );
                        report.cleaned.push(dead);
                    }
                    // another process is on it, or was faster
                    Err(
                        NodeCleanupFailure::ResourcesAlreadyCleanedUp
                        | NodeCleanupFailure::AnotherInstanceIsCleaningUpTheNode,
                    ) => {}
                    Err(e) => {
                        tracing::error!(node_id = %dead.node_id, pid = ?dead.pid, error = ?e,
                            "could not remove the resources of a dead node");
                        report.failed.push((dead, format!("{e:?}")));
                    }
                }
            }
            NodeState::Inaccessible(id) => {
                tracing::debug!(node_id = %id, "node not accessible (permissions)");
            }
            NodeState::Undefined(id) => {
                tracing::warn!(node_id = %id, "node in an undefined state");
            }
        }
        CallbackProgression::Continue
    })
    .map_err(ice("Node::list"))?;
    Ok(report)
}
