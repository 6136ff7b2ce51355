//! LIBERO-Para evaluation (episodes, runner, results files, metrics, reports). Not built yet: see the evaluation issue.
