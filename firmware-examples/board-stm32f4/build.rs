//! Writes memory.x (STM32F407xG) into OUT_DIR and puts OUT_DIR on the linker
//! search path (see ../qemu-mps2-an386/build.rs for why not a crate-root memory.x).
use std::{env, fs, path::PathBuf};

fn main() {
    let out = PathBuf::from(env::var_os("OUT_DIR").unwrap());
    fs::write(out.join("memory.x"), include_bytes!("stm32f407-memory.x")).unwrap();
    println!("cargo:rustc-link-search={}", out.display());
    println!("cargo:rerun-if-changed=stm32f407-memory.x");
    println!("cargo:rerun-if-changed=build.rs");
}
