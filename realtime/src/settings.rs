//! Settings files: read a TOML file and parse it with every error naming the file, and
//! the field and value where a check refuses one. The processes' settings and the plant's
//! scene and scenario files share this one error, so that each says only what it checks.

use std::path::{Path, PathBuf};

use serde::de::DeserializeOwned;

/// Why a settings file was refused; `kind` says what the file is ("controller settings",
/// "scene file").
#[derive(Debug, thiserror::Error)]
pub enum SettingsError {
    #[error("cannot read {kind} {path}: {source}")]
    Read {
        kind: &'static str,
        path: PathBuf,
        #[source]
        source: std::io::Error,
    },
    #[error("{kind} {path}: {source}")]
    Parse {
        kind: &'static str,
        path: PathBuf,
        #[source]
        source: Box<toml::de::Error>,
    },
    #[error("{kind} {path}: {field} = {value}: {why}")]
    Invalid {
        kind: &'static str,
        path: PathBuf,
        field: String,
        value: String,
        why: &'static str,
    },
}

/// One settings file of one kind: what its errors name.
#[derive(Debug, Clone, Copy)]
pub struct SettingsFile<'a> {
    pub kind: &'static str,
    pub path: &'a Path,
}

impl<'a> SettingsFile<'a> {
    pub fn new(kind: &'static str, path: &'a Path) -> Self {
        Self { kind, path }
    }

    /// The file's text.
    pub fn read(&self) -> Result<String, SettingsError> {
        std::fs::read_to_string(self.path).map_err(|source| SettingsError::Read {
            kind: self.kind,
            path: self.path.to_path_buf(),
            source,
        })
    }

    /// `text` (this file's) as `T`.
    pub fn parse<T: DeserializeOwned>(&self, text: &str) -> Result<T, SettingsError> {
        toml::from_str(text).map_err(|source| SettingsError::Parse {
            kind: self.kind,
            path: self.path.to_path_buf(),
            source: Box::new(source),
        })
    }

    /// A check's refusal of `field`'s `value`.
    pub fn invalid(
        &self,
        field: impl Into<String>,
        value: impl Into<String>,
        why: &'static str,
    ) -> SettingsError {
        SettingsError::Invalid {
            kind: self.kind,
            path: self.path.to_path_buf(),
            field: field.into(),
            value: value.into(),
            why,
        }
    }
}
