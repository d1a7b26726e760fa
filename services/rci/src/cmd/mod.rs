pub mod bench;
pub mod costs;
pub mod dataset;
pub mod env;
pub mod job;
pub mod learn;
pub mod policy;
pub mod run;
