//! The one error type of the store layer. Every variant names what and where.

use std::path::PathBuf;

#[derive(Debug, thiserror::Error)]
pub enum StoreError {
    #[error("{path}: {source}")]
    Io {
        path: PathBuf,
        source: std::io::Error,
    },
    #[error("{path}: not found ({what})")]
    NotFound { path: PathBuf, what: String },
    #[error("{path}: already exists (pass overwrite=True to replace it)")]
    Exists { path: PathBuf },
    #[error("{path}: invalid store metadata: {reason}")]
    Metadata { path: PathBuf, reason: String },
    #[error("{path}: corrupted shard: {reason}")]
    Corrupt { path: PathBuf, reason: String },
    #[error("{path}: corrupted index: {reason}")]
    CorruptIndex { path: PathBuf, reason: String },
    #[error("{path}: stale index: {reason}")]
    StaleIndex { path: PathBuf, reason: String },
    #[error("{path}: the store was replaced (re-converted) after it was opened; open it again")]
    Replaced { path: PathBuf },
    #[error("{0}")]
    InvalidArgument(String),
    #[error("{0}")]
    OutOfRange(String),
    #[error("{0}")]
    Dtype(String),
}

impl StoreError {
    pub fn replaced(path: impl Into<PathBuf>) -> Self {
        StoreError::Replaced { path: path.into() }
    }

    pub fn io(path: impl Into<PathBuf>, source: std::io::Error) -> Self {
        let path = path.into();
        if source.kind() == std::io::ErrorKind::NotFound {
            StoreError::NotFound {
                path,
                what: source.to_string(),
            }
        } else {
            StoreError::Io { path, source }
        }
    }

    pub fn metadata(path: impl Into<PathBuf>, reason: impl Into<String>) -> Self {
        StoreError::Metadata {
            path: path.into(),
            reason: reason.into(),
        }
    }

    pub fn corrupt(path: impl Into<PathBuf>, reason: impl Into<String>) -> Self {
        StoreError::Corrupt {
            path: path.into(),
            reason: reason.into(),
        }
    }

    pub fn invalid(msg: impl Into<String>) -> Self {
        StoreError::InvalidArgument(msg.into())
    }
}

pub type Result<T, E = StoreError> = std::result::Result<T, E>;
