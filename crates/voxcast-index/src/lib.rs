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
//! * [`store_index`] — an index of a store: leaf ranges read in bounded memory, one tree per
//!   temporal region (T-BON: per step), the checksummed on-disk form, query traversal with
//!   controllable delayed fetching.

#![cfg_attr(test, allow(clippy::unwrap_used))]

pub mod entropy;
pub mod quantize;
pub mod regions;
pub mod store_index;
pub mod tree;
