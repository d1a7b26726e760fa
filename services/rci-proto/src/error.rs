//! [`FieldError`]: the one form every refused request takes, `field: problem`.

use std::fmt::Display;

/// A refused field of a request or message: `field` is its message path (`chunk[3].rewards`,
/// `spec.budget_percentile`), `problem` says what is wrong with it. Displayed as
/// `field: problem`, which is the text of the INVALID_ARGUMENT status a client sees.
#[derive(Debug, Clone, PartialEq, Eq, thiserror::Error)]
#[error("{field}: {problem}")]
pub struct FieldError {
    pub field: String,
    pub problem: String,
}

impl FieldError {
    pub fn new(field: impl Display, problem: impl Display) -> Self {
        Self {
            field: field.to_string(),
            problem: problem.to_string(),
        }
    }
}

impl From<FieldError> for tonic::Status {
    fn from(e: FieldError) -> Self {
        tonic::Status::invalid_argument(e.to_string())
    }
}
