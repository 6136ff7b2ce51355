//! The simulator's tests against robosuite's trajectories and frames: one test binary whose modules
//! are the files beside this one (one link and one set of adapter contexts for all of them, instead
//! of one per file).

mod common;

mod batch;
mod reference;
mod render;
mod sample;
