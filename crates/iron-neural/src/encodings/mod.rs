//! Input encodings of the fields, one per file.
//!
//! - [`positional`]: the fixed positional encoding γ_L of IDR/NeuS (docs/method.md §2), with its
//!   diagonal Jacobian.
//! - [`hash`]: instant-NGP's trainable multiresolution hash encoding, the input of the `fast`
//!   preset's SDF (docs/architecture.md, "Fast fields").

pub mod hash;
pub mod positional;

pub use hash::{HashGrid, HashGridConfig};
pub use positional::PositionalEncoding;
