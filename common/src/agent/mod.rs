//! The learned agent (feature `agent`, tch): what trains and acts with the
//! recurrent actor-critic.
//!
//! - [`policy`]: the recurrent actor-critic network, flat weights;
//! - [`sequence`]: exact recurrent runs over sequences with episode starts;
//! - [`rollout`]: rollout workers and trajectory chunks;
//! - [`model_agent`]: a learned policy as an evaluation agent.

pub mod model_agent;
pub mod policy;
pub mod rollout;
pub mod sequence;
