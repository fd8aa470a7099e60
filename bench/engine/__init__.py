"""The engine: plans a run into episodes, rolls them out, and files their records; it knows no CLI and no
particular benchmark (suites plan their own episodes through `bench.suites.protocol.Suite`)."""
