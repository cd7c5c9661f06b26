//! The Information-Aware 2^n tree (dissertation §4.1), built in steps:
//!
//! * [`quantize`] — the Lloyd–Max quantizer that turns float samples into the few states the
//!   entropy estimates count (§4.1.1).
//! * [`entropy`] — per-dimension entropies of sampled subvolumes (eqs. 4.1–4.6) and the
//!   spatio-temporal entropy ratio.
//! * [`regions`] — temporal regions detected from the ratio series (the dissertation chose them
//!   by hand; here an optimal piecewise-constant segmentation with a penalty per region).
//!
//! * [`tree`] — branch-on-need 2^n trees over leaf blocks (IA, plain 2^n; T-BON as one spatial
//!   tree per step), with active-leaf queries for an isovalue and a hyperplane.
//!
//! The on-disk form, the bricks layout and index-driven fetching come next (issue 3).

#![cfg_attr(test, allow(clippy::unwrap_used))]

pub mod entropy;
pub mod quantize;
pub mod regions;
pub mod tree;
