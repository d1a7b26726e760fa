pub mod bench;
pub mod bench_learners;
pub mod costs;
pub mod dataset;
pub mod env;
pub mod learn;
pub mod policy;
pub mod run;
