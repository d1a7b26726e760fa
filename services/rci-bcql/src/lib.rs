//! BCQ-Lagrangian (being written).
