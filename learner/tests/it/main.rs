//! The `learner` crate's integration tests, one binary (one link against
//! libtorch instead of one per file): the command line as a process, the
//! TensorBoard logs read back by TensorBoard's own reader, and training
//! runs through the library.

mod cli;
mod tensorboard;
mod training;
