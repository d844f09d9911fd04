"""Pure estimator core: numpy only, no I/O, no wall clock. Time comes from sample timestamps."""
