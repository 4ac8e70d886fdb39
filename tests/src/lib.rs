//! Cross-crate and end-to-end tests of MASt3R-Nav live in `tests/tests/`; this crate has no library
//! code of its own.
