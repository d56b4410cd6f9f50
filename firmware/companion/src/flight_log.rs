//! Writes the flight log (`evpilot_core::flight_log`'s format): the header when the flight starts,
//! then each record straight to the file as its period ends, so that a crash loses nothing but
//! the period in progress.

use std::fs::File;
use std::io::Write;
use std::path::{Path, PathBuf};

use evpilot_core::flight_log::{LogHeader, LogRecord};

use crate::{CompanionError, io_error};

/// An open flight log.
pub struct FlightLogWriter {
    path: PathBuf,
    file: File,
    /// Records written.
    pub records: u64,
}

/// `pattern` with `{time}` replaced by `unix_s`.
pub fn expand_path(pattern: &Path, unix_s: u64) -> PathBuf {
    PathBuf::from(pattern.to_string_lossy().replace("{time}", &unix_s.to_string()))
}

impl FlightLogWriter {
    /// Creates `path` (and its directory) and writes `header`.
    pub fn create(path: &Path, header: &LogHeader) -> Result<Self, CompanionError> {
        if let Some(dir) = path.parent().filter(|d| !d.as_os_str().is_empty()) {
            std::fs::create_dir_all(dir).map_err(io_error(format!("creating {}", dir.display())))?;
        }
        let mut file = File::create(path).map_err(io_error(format!("creating {}", path.display())))?;
        file.write_all(&header.encode()).map_err(io_error(format!("writing {}", path.display())))?;
        Ok(Self { path: path.to_path_buf(), file, records: 0 })
    }

    /// The log's path.
    pub fn path(&self) -> &Path {
        &self.path
    }

    /// Appends `record`.
    pub fn write(&mut self, record: &LogRecord) -> Result<(), CompanionError> {
        self.file.write_all(&record.encode()).map_err(io_error(format!("writing {}", self.path.display())))?;
        self.records += 1;
        Ok(())
    }
}
