//! One writer per output: an exclusive advisory lock (flock) on a lock file that holds the
//! writer's pid, held for the writer's life and released by the OS when the process ends, even
//! by `kill -9`. Used by results files, demonstration folders and training runs.

use std::fs::{File, OpenOptions, TryLockError};
use std::io::{Read, Seek, SeekFrom, Write};
use std::path::Path;

use crate::{file_err, Result};

/// The lock of `what` (named in the error), kept while the returned file lives.
pub fn exclusive(lock_file: &Path, what: &Path) -> Result<File> {
    let mut f = OpenOptions::new()
        .create(true)
        .truncate(false)
        .read(true)
        .write(true)
        .open(lock_file)
        .map_err(|e| file_err(lock_file.display(), e))?;
    match f.try_lock() {
        Ok(()) => {}
        Err(TryLockError::WouldBlock) => {
            let mut holder = String::new();
            let _ = f.read_to_string(&mut holder);
            return Err(file_err(
                what.display(),
                format!(
                    "is being written by another process (pid {}); one writer at a time",
                    holder.trim()
                ),
            ));
        }
        Err(TryLockError::Error(e)) => return Err(file_err(lock_file.display(), e)),
    }
    // the pid is informative only: the lock is what excludes
    let _ = f.set_len(0);
    let _ = f.seek(SeekFrom::Start(0));
    let _ = write!(f, "{}", std::process::id());
    let _ = f.flush();
    Ok(f)
}
