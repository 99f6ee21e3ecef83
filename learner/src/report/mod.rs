//! What people look at: evaluation tables (terminal, CSV), learning curves,
//! the paper's Fig. 3 and sweeps of an `[env]` probability (JSON, CSV, SVG).
//!
//! - [`tables`]: evaluation reports as tables and CSV;
//! - [`plot`]: learning curves as SVG, per run or grouped;
//! - [`fig3`]: the paper's Fig. 3 (`learner report`);
//! - [`sweep`]: a checkpoint and the baselines as one probability varies.

pub mod fig3;
pub mod plot;
pub mod sweep;
pub mod tables;
