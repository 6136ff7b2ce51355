//! The engine's tests: kernels against their CPU twins, the recorder, host devices: one test binary
//! whose modules are the files beside this one (one link and one set of adapter contexts for all of
//! them, instead of one per file).

mod backward;
mod engine_core;
mod host_device;
mod kernels;
