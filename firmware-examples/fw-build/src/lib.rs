//! The one build-script helper of the sqdm firmware crates.
//!
//! cortex-m-rt's `link.x` includes a file named `memory.x` from the linker
//! search path. Every firmware crate's `build.rs` is one call of
//! [`install_memory_x`] with the crate's MEMORY file (the MPS2 images share
//! `../mps2-memory.x`; the STM32F4 board has its own):
//!
//! ```text
//! // build.rs
//! fn main() {
//!     fw_build::install_memory_x("../mps2-memory.x");
//! }
//! ```
//!
//! It copies that file to `$OUT_DIR/memory.x` and puts `$OUT_DIR` on the
//! link search path. There is deliberately no file *named* `memory.x` in
//! any crate or in the workspace root: the linker searches its working
//! directory first, so such a file would silently override the copy.
//!
//! Build scripts run on the host and report a broken set-up by panicking
//! (cargo shows the message as the build error); nothing here reaches a
//! firmware.

use std::path::{Path, PathBuf};
use std::{env, fs};

/// Copies the MEMORY file `memory` (a path relative to the crate's
/// manifest directory) to `$OUT_DIR/memory.x`, adds `$OUT_DIR` to the link
/// search path and tells cargo to rerun the build script when the file
/// changes.
///
/// # Panics
///
/// If `CARGO_MANIFEST_DIR` or `OUT_DIR` is not set (not run by cargo), or
/// the file cannot be read or written: the build fails with the path.
pub fn install_memory_x(memory: &str) {
    let manifest = env_path("CARGO_MANIFEST_DIR");
    let out = env_path("OUT_DIR");
    let source = manifest.join(memory);
    let target = out.join("memory.x");
    if let Err(e) = copy(&source, &target) {
        panic!(
            "fw-build: cannot install {} as {}: {e}",
            source.display(),
            target.display()
        );
    }
    println!("cargo:rustc-link-search={}", out.display());
    println!("cargo:rerun-if-changed={}", source.display());
    println!("cargo:rerun-if-changed=build.rs");
}

fn env_path(var: &str) -> PathBuf {
    match env::var_os(var) {
        Some(v) => PathBuf::from(v),
        None => panic!("fw-build: {var} is not set (call install_memory_x from a build script)"),
    }
}

fn copy(source: &Path, target: &Path) -> std::io::Result<()> {
    let bytes = fs::read(source)?;
    fs::write(target, bytes)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn copies_the_file_byte_for_byte() {
        let dir = env::temp_dir().join(format!("fw-build-test-{}", std::process::id()));
        fs::create_dir_all(&dir).unwrap();
        let (src, dst) = (dir.join("m.x"), dir.join("memory.x"));
        fs::write(&src, b"MEMORY { }\n").unwrap();
        copy(&src, &dst).unwrap();
        assert_eq!(fs::read(&dst).unwrap(), b"MEMORY { }\n");
        assert!(copy(&dir.join("missing.x"), &dst).is_err());
        fs::remove_dir_all(&dir).unwrap();
    }
}
