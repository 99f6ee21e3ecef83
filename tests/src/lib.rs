//! Integration tests of dialnav live in `tests/tests/`; this crate has no code of its own.
