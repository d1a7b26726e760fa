//! Return decomposition (being written).
