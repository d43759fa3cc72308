//! Trajectories and waypoints out of recordings, as CSV and TUM, streaming.
//!
//! For each file `NAME.mcap`, into `DIR/NAME/`:
//!
//! - `<robot>.csv`: header `t,x,y,theta`, one line per state (s, m, m, rad);
//! - `<robot>.tum`: TUM RGB-D trajectory format, `timestamp tx ty tz qx qy qz qw` (space
//!   separated, no header): the simulated time in seconds, `z = 0` and the unit
//!   quaternion of the heading about z, `(0, 0, sin θ/2, cos θ/2)`;
//! - `<follower>_waypoints.csv`: header `t,x,y,theta`, the waypoint of each error sample;
//! - `<follower>_waypoints.tum`: the same waypoints as TUM, at the same times as the
//!   follower's own `<follower>.tum`, so `evo_ape tum f1_waypoints.tum f1.tum` gives the
//!   follower's tracking error with no conversion.
//!
//! Lines are written as messages are read: memory does not grow with the file.

use std::collections::BTreeMap;
use std::fs::File;
use std::io::{BufWriter, Write};
use std::path::{Path, PathBuf};

use flotilla_core::sim::RobotState;
use flotilla_proto::{Stamped, TrackingError};

use crate::error::AnalysisError;
use crate::reader::{ReadSummary, Visitor, read_recording};

/// The quaternion `(qx, qy, qz, qw)` of a rotation by `yaw` about z.
#[must_use]
pub fn yaw_quaternion(yaw: f64) -> [f64; 4] {
    let half = yaw / 2.0;
    [0.0, 0.0, half.sin(), half.cos()]
}

/// One TUM line (no newline).
#[must_use]
pub fn tum_line(t: f64, x: f64, y: f64, yaw: f64) -> String {
    let [qx, qy, qz, qw] = yaw_quaternion(yaw);
    format!("{t:.9} {x:.17e} {y:.17e} 0 {qx} {qy} {qz:.17e} {qw:.17e}")
}

struct Writers {
    dir: PathBuf,
    files: BTreeMap<String, BufWriter<File>>,
    written: Vec<PathBuf>,
    failure: Option<AnalysisError>,
}

impl Writers {
    fn line(&mut self, name: &str, header: Option<&str>, text: &str) {
        if self.failure.is_some() {
            return;
        }
        let path = self.dir.join(name);
        let io = |action| {
            let path = path.clone();
            move |source| AnalysisError::Io { path, action, source }
        };
        let result = (|| {
            if !self.files.contains_key(name) {
                let mut w = BufWriter::new(File::create(&path).map_err(io("create"))?);
                if let Some(h) = header {
                    writeln!(w, "{h}").map_err(io("write"))?;
                }
                self.files.insert(name.to_owned(), w);
                self.written.push(path.clone());
            }
            if let Some(w) = self.files.get_mut(name) {
                writeln!(w, "{text}").map_err(io("write"))?;
            }
            Ok(())
        })();
        if let Err(e) = result {
            self.failure = Some(e);
        }
    }

    fn finish(mut self) -> Result<Vec<PathBuf>, AnalysisError> {
        if let Some(e) = self.failure.take() {
            return Err(e);
        }
        for (name, mut w) in std::mem::take(&mut self.files) {
            w.flush().map_err(|source| AnalysisError::Io {
                path: self.dir.join(name),
                action: "write",
                source,
            })?;
        }
        self.written.sort();
        Ok(self.written)
    }
}

impl Visitor for Writers {
    fn state(&mut self, s: &Stamped<RobotState>) {
        let t = s.stamp.sim_time.as_secs_f64();
        let p = s.value.pose;
        let id = s.stamp.robot_id.as_str();
        self.line(&format!("{id}.csv"), Some("t,x,y,theta"), &format!("{t},{},{},{}", p.x, p.y, p.theta));
        self.line(&format!("{id}.tum"), None, &tum_line(t, p.x, p.y, p.theta));
    }

    fn error(&mut self, s: &Stamped<TrackingError>) {
        let t = s.stamp.sim_time.as_secs_f64();
        let w = s.value.waypoint;
        let id = s.stamp.robot_id.as_str();
        self.line(
            &format!("{id}_waypoints.csv"),
            Some("t,x,y,theta"),
            &format!("{t},{},{},{}", w.x, w.y, w.theta),
        );
        self.line(&format!("{id}_waypoints.tum"), None, &tum_line(t, w.x, w.y, w.theta));
    }
}

/// What [`export`] wrote for one file.
#[derive(Debug, Clone)]
pub struct Exported {
    /// The recording.
    pub input: PathBuf,
    /// The files written, sorted.
    pub files: Vec<PathBuf>,
    /// What was read (truncation included).
    pub read: ReadSummary,
}

fn stem(path: &Path) -> String {
    path.file_stem().map_or_else(|| "recording".to_owned(), |s| s.to_string_lossy().into_owned())
}

/// Exports every file's trajectories and waypoints into `out/<file stem>/`.
pub fn export(files: &[PathBuf], out: &Path) -> Result<Vec<Exported>, AnalysisError> {
    if files.is_empty() {
        return Err(AnalysisError::NoInput);
    }
    let mut seen: BTreeMap<String, &PathBuf> = BTreeMap::new();
    for f in files {
        if let Some(first) = seen.insert(stem(f), f) {
            return Err(AnalysisError::DuplicateStem {
                first: first.clone(),
                second: f.clone(),
                stem: stem(f),
            });
        }
    }
    let mut done = Vec::new();
    for input in files {
        let dir = out.join(stem(input));
        std::fs::create_dir_all(&dir).map_err(|source| AnalysisError::Io {
            path: dir.clone(),
            action: "create the folder",
            source,
        })?;
        let mut writers = Writers { dir, files: BTreeMap::new(), written: Vec::new(), failure: None };
        let read = read_recording(input, &mut writers)?;
        done.push(Exported { input: input.clone(), files: writers.finish()?, read });
    }
    Ok(done)
}
