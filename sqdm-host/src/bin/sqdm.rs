//! The `sqdm` command line.
fn main() {}
