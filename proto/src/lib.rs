//! dialnav-proto: the only wire boundary of dialnav.
//!
//! The `dialnav.v1` gRPC contract (`Join`, `Weights`, `PushTrajectories`) and
//! every conversion between wire and domain types arrive with the
//! distributed-training issue; until then no crate talks over the network, and
//! this crate holds no code.
