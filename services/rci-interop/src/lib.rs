//! Datasets in the formats the field already uses, so RCI's stop-labeled and redistributed
//! data can leave this project and users' own data can come in:
//!
//! * [`dsrl`]: DSRL's HDF5 layout (what OSRL trains from), export and import;
//! * [`minari`]: Minari's Arrow storage, export.
//!
//! Both map one [`rci_core::TrajectoryBatch`] to the foreign layout and back; neither
//! knows Parquet, gRPC or any service. Every export is atomic (built in a hidden sibling,
//! fsynced, renamed into place) and refuses an existing target, so nothing stored is lost.
//!
//! # Why `hdf5-pure` and not the `hdf5` crate
//!
//! The `hdf5` crates (and the maintained fork `hdf5-metno`) bind libhdf5: every machine
//! building RCI would need Debian's `libhdf5-dev` (a system install outside the project's
//! setup) and a version the binding supports. `hdf5-pure` is pure Rust (no C, no build
//! script), writes files h5py and libhdf5 read, and reads what h5py writes, chunked and
//! gzip-compressed included, which is what DSRL's published files are. The tests check
//! both directions against h5py, and the exports against DSRL's own loader and OSRL's
//! `TransitionDataset`.

mod atomic;
pub mod dsrl;
mod error;
pub mod minari;

pub use error::InteropError;
