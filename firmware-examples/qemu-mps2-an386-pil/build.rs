//! Writes memory.x into OUT_DIR and puts OUT_DIR on the linker search path.
//! (No memory.x in the crate or workspace root: one there would silently win
//! over this one, because the linker looks in its working directory first.)
use std::{env, fs, path::PathBuf};

fn main() {
    let out = PathBuf::from(env::var_os("OUT_DIR").unwrap());
    fs::write(out.join("memory.x"), include_bytes!("../mps2-memory.x")).unwrap();
    println!("cargo:rustc-link-search={}", out.display());
    println!("cargo:rerun-if-changed=../mps2-memory.x");
    println!("cargo:rerun-if-changed=build.rs");
}
