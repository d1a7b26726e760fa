pub mod bench;
pub mod dataset;
pub mod env;
pub mod run;
