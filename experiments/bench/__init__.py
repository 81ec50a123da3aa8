"""The benchmark suite: one entry point, one module per benchmark, one shared module (`common`).

    python -m experiments.bench                       # the list: what each measures, how long it takes here
    python -m experiments.bench NAME --help           # one benchmark: what it measures, its options
    python -m experiments.bench NAME [--quick] [--json OUT] [options]

Each benchmark module declares, besides its docstring (what it measures and how long it takes here):
- `QUICK`: the option defaults of `--quick`, tiny shapes and one repeat, so the tests can run every
  benchmark end to end (`tests/test_bench.py`); its figures mean nothing;
- `NEEDS`: the modules it needs beyond tdc_jax's own (`torch`: `pip install -e '.[bench]'`);
- `add_arguments(parser)` and `run(args) -> dict`, the figures; the entry point puts the run record
  (`common.run_record`: date, command, machine, commit, load) at the head of the JSON.
"""

BENCHMARKS = ("network", "components", "conv_grad", "scaling", "geometry", "train", "data", "ab", "predict")
