//! Sending a scan's results to the hospital's PACS by DICOM C-STORE (issue 23).
//!
//! When a scan's results are ready (and a `[pacs]` table is configured) the scan is queued
//! ([`queue`]); the PACS thread ([`worker`]) builds its three instances ([`objects`]: the coronal
//! image, the annotated coronal image, the structured report of the curves from [`sr`]) and
//! stores them in one association ([`scu`], dicom-rs's `dicom-ul`), retrying with a doubling
//! back-off. The layers, lowest first: `config` ← `queue` (records only; the API reads it) ←
//! `objects`, `scu` ← `worker` (started by `serve`).
pub mod config;
pub mod objects;
pub mod queue;
pub mod scu;
pub mod sr;
pub mod worker;
