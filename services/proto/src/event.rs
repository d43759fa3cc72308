//! Fleet events in plain words: the one description of a [`v1::FleetEvent`] that the
//! recorder writes to Foxglove's Log panel and `flotilla-analysis report` prints.

use crate::v1::{self, FleetEventKind};

impl v1::FleetEvent {
    /// A new event of `kind` about `subject` (empty for fleet-wide events). The plant fills
    /// in the tick, sequence, time and formation epoch when it publishes it.
    #[must_use]
    pub fn about(kind: FleetEventKind, subject: &str, role: &str, detail: impl Into<String>) -> Self {
        Self {
            kind: kind as i32,
            subject: subject.to_owned(),
            role: role.to_owned(),
            detail: detail.into(),
            ..Self::default()
        }
    }

    /// The kind's short name (`peer-joined`, `robot-stopped`, …; `unknown` when the
    /// number is not one this build knows).
    #[must_use]
    pub fn kind_name(&self) -> &'static str {
        match FleetEventKind::try_from(self.kind) {
            Ok(FleetEventKind::PeerJoined) => "peer-joined",
            Ok(FleetEventKind::PeerLeft) => "peer-left",
            Ok(FleetEventKind::RobotStopped) => "robot-stopped",
            Ok(FleetEventKind::RobotResumed) => "robot-resumed",
            Ok(FleetEventKind::FormationChanged) => "formation-changed",
            Ok(FleetEventKind::ClockPaused) => "clock-paused",
            Ok(FleetEventKind::ClockResumed) => "clock-resumed",
            Ok(FleetEventKind::PeerSilent) => "peer-silent",
            Ok(FleetEventKind::PeerAnswering) => "peer-answering",
            Ok(FleetEventKind::ActuatorLimited) => "actuator-limited",
            Ok(FleetEventKind::RecorderFailed) => "recorder-failed",
            Ok(FleetEventKind::Unspecified) | Err(_) => "unknown",
        }
    }

    /// Whether the event is bad news for the run (Foxglove shows it as a warning).
    #[must_use]
    pub fn is_warning(&self) -> bool {
        matches!(
            FleetEventKind::try_from(self.kind),
            Ok(FleetEventKind::PeerLeft
                | FleetEventKind::RobotStopped
                | FleetEventKind::PeerSilent
                | FleetEventKind::ActuatorLimited
                | FleetEventKind::RecorderFailed)
        )
    }

    /// One line: `robot-stopped f2: command timeout (520 ms)`.
    #[must_use]
    pub fn describe(&self) -> String {
        let mut line = self.kind_name().to_owned();
        match (self.role.is_empty(), self.subject.is_empty()) {
            (false, false) => line += &format!(" {}/{}", self.role, self.subject),
            (true, false) => line += &format!(" {}", self.subject),
            _ => {}
        }
        if FleetEventKind::try_from(self.kind) == Ok(FleetEventKind::FormationChanged) {
            line += &format!(" (epoch {})", self.formation_epoch);
        }
        if !self.detail.is_empty() {
            line += &format!(": {}", self.detail);
        }
        line
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn descriptions() {
        let e = v1::FleetEvent::about(FleetEventKind::RobotStopped, "f2", "", "command timeout (520 ms)");
        assert_eq!(e.describe(), "robot-stopped f2: command timeout (520 ms)");
        assert!(e.is_warning());
        let e = v1::FleetEvent::about(FleetEventKind::PeerJoined, "f1", "follower", "");
        assert_eq!(e.describe(), "peer-joined follower/f1");
        assert!(!e.is_warning());
        let mut e = v1::FleetEvent::about(FleetEventKind::FormationChanged, "", "", "shape=line");
        e.formation_epoch = 2;
        assert_eq!(e.describe(), "formation-changed (epoch 2): shape=line");
        let e = v1::FleetEvent { kind: 99, ..v1::FleetEvent::default() };
        assert_eq!(e.kind_name(), "unknown");
    }
}
