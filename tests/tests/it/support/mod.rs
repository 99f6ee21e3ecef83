//! What the process and wire tests share: certificates made in the test
//! and the learner and actor processes.

pub mod certs;
pub mod procs;
