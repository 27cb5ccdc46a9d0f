"""What every study shares (docs/DESIGN.md §1): folders and cells, the run grid, executors, resources,
interrupts, statistics, figures, table reading, paths, the contract and the between-chunk hooks.
Imports neither a study nor the command line (tests/test_layering.py)."""
