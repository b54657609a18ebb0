//! The error type shared by the URDF model and the arm solvers.

/// What went wrong loading the robot model or solving its kinematics.
///
/// Every message is a single line; model errors start with the URDF's source
/// (its path, or a label for an in-memory string).
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
pub enum KinematicsError {
    /// The URDF file could not be read.
    #[error("{path}: cannot read the URDF: {message}")]
    Io {
        /// The file asked for.
        path: String,
        /// The operating system's reason.
        message: String,
    },
    /// The URDF is not well-formed XML or not a URDF robot.
    #[error("{source_name}: cannot parse the URDF: {message}")]
    Parse {
        /// Path or label of the URDF.
        source_name: String,
        /// The parser's reason, flattened to one line.
        message: String,
    },
    /// The URDF parsed but does not describe this robot consistently.
    #[error("{source_name}: {message}")]
    Invalid {
        /// Path or label of the URDF.
        source_name: String,
        /// What is wrong.
        message: String,
    },
    /// No link of that name.
    #[error("unknown link `{0}`")]
    UnknownLink(String),
    /// A joint-position slice of the wrong length.
    #[error("expected {expected} joint positions, got {got}")]
    WrongLength {
        /// Length required.
        expected: usize,
        /// Length given.
        got: usize,
    },
    /// A NaN or infinite input.
    #[error("{0} must be finite")]
    NonFinite(&'static str),
    /// No joint configuration within the limits reaches the pose.
    #[error(
        "pose unreachable ({reason}): tool0 is {distance:.3} m from the shoulder, \
         the UR5 reaches at most {reach:.3} m"
    )]
    Unreachable {
        /// Distance from the shoulder (base_link (0, 0, d1)) to the tool0 target, m.
        distance: f64,
        /// Upper bound of that distance over the workspace, m.
        reach: f64,
        /// Why the solver gave up.
        reason: &'static str,
    },
    /// The Panda's differential IK found no configuration within the limits
    /// that reaches the pose.
    #[error("pose not reached by the {robot}: {reason}")]
    NotConverged {
        /// The arm (`franka`).
        robot: &'static str,
        /// Why the solver gave up, with the residuals where it tried.
        reason: String,
        /// Position residual of the best configuration tried (for a target
        /// beyond reach: how far beyond), m.
        position_error: f64,
        /// Rotation residual of the best configuration tried (0 for a target
        /// beyond reach), rad.
        rotation_error: f64,
    },
}
