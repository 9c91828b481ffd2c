//! Errors of the dmc env, each mapped to an ABI status in `abi.rs`.

/// What can go wrong creating or running a dmc env.
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
pub enum DmcError {
    /// The TOML config is malformed or names an unknown task, key or value.
    #[error("dmc config: {0}")]
    Config(String),
    /// The DMC model files are not where the config says.
    #[error("dmc assets: {0}")]
    MissingAssets(String),
    /// A model failed to load or does not have the expected structure.
    #[error("dmc model: {0}")]
    Model(String),
    /// The renderer (EGL/OpenGL context) could not be created or failed to draw.
    #[error("dmc renderer: {0}")]
    Renderer(String),
    /// An argument is malformed: wrong length, out of range, wrong call order.
    #[error("dmc: {0}")]
    InvalidInput(String),
    /// An action value is NaN or infinite.
    #[error("dmc: {0}")]
    NonFinite(String),
    /// A saved state blob is malformed or belongs to another task.
    #[error("{0}")]
    State(String),
    /// The simulation could not do what was asked (e.g. no contact-free initial height).
    #[error("dmc physics: {0}")]
    Physics(String),
}
