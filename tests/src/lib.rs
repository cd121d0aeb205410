//! End-to-end tests of pickcell live in `tests/tests/`; this library is empty.
