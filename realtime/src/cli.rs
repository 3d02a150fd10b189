//! What vocam's commands share, whichever crate holds them: JSON figures written whole to
//! a file given on the command line, the warning that a debug build measures nothing worth
//! quoting, and the folder of the running binary (where its sibling process binaries are).

use std::path::{Path, PathBuf};

/// A file a command could not write, named.
#[derive(Debug, thiserror::Error)]
#[error("cannot write {path}: {source}")]
pub struct WriteError {
    pub path: PathBuf,
    #[source]
    pub source: std::io::Error,
}

/// Writes `value` as JSON to `path`, if one is given (atomically: whole or not at all).
pub fn write_json_to(path: Option<&Path>, value: &impl serde::Serialize) -> Result<(), WriteError> {
    match path {
        Some(path) => crate::report::write_json(path, value).map_err(|source| WriteError {
            path: path.to_path_buf(),
            source,
        }),
        None => Ok(()),
    }
}

/// Says so when this is a debug build (whose timings are no benchmark figures).
pub fn warn_if_debug_build() {
    if cfg!(debug_assertions) {
        eprintln!("vocam: warning: this is a debug build; benchmark figures need --release");
    }
}

/// The folder of the running binary, where its sibling binaries are.
pub fn bin_dir() -> std::io::Result<PathBuf> {
    let exe = std::env::current_exe()?;
    Ok(exe.parent().map(PathBuf::from).unwrap_or_default())
}
