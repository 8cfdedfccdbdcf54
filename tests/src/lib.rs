//! Integration tests of curio live in `tests/`.
