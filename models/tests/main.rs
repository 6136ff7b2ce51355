//! The models' tests against their references: one test binary whose modules are the files beside
//! this one (one link and one set of adapter contexts for all of them, instead of one per file).

mod bert;
mod dinov2;
mod expert;
mod expert_train;
mod fuzz_parsers;
mod half_checkpoints;
mod nn_train;
mod paravla;
mod preprocess;
mod smolvla;
mod t5;
mod text_cache;
mod tokenizer;
