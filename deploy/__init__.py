"""Running things: the command-line interface, launcher, fault schedules, experiments, benchmarks."""
