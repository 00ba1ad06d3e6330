//! Errors that name the database file and, where there is one, the image or pair.

use std::path::PathBuf;

pub type Result<T> = std::result::Result<T, ColmapError>;

#[derive(Debug, thiserror::Error)]
pub enum ColmapError {
    #[error("{}: no such file", file.display())]
    Missing { file: PathBuf },
    #[error("{}: not an SQLite database, so not a COLMAP database", file.display())]
    NotSqlite { file: PathBuf },
    #[error("{}: not a COLMAP database: {reason}", file.display())]
    NotColmap { file: PathBuf, reason: String },
    #[error(
        "{}: the database is locked by another program (COLMAP's GUI or a running command?); \
         nothing was changed",
        file.display()
    )]
    Locked { file: PathBuf },
    #[error("{}: {reason}", file.display())]
    Invalid { file: PathBuf, reason: String },
    #[error("{}: {what}", file.display())]
    Sqlite {
        file: PathBuf,
        what: String,
        #[source]
        source: rusqlite::Error,
    },
}

/// SQLite's error, told apart where a user can act on it: a busy or locked file, a file that is
/// not a database.
pub(crate) fn sqlite(
    file: &std::path::Path,
    what: impl FnOnce() -> String,
) -> impl FnOnce(rusqlite::Error) -> ColmapError {
    move |source| {
        let file = file.to_path_buf();
        match source.sqlite_error_code() {
            Some(rusqlite::ErrorCode::DatabaseBusy | rusqlite::ErrorCode::DatabaseLocked) => {
                ColmapError::Locked { file }
            }
            Some(rusqlite::ErrorCode::NotADatabase) => ColmapError::NotSqlite { file },
            _ => ColmapError::Sqlite {
                file,
                what: what(),
                source,
            },
        }
    }
}
