//! Velocity inference (§3.1).
