"""The studies and benchmarks behind docs/. Run each from the repository root as a module:
`python -m experiments.<name>` (for example `python -m experiments.studies table1`)."""
