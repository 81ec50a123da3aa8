"""The paper's experiments as config files, and the benchmark scripts (installed as `tdc_jax.experiments`).

Each config `<name>.py` defines `get_config() -> TrainConfig` and says in its docstring the command that
runs it and the result to expect; `tdc-jax train --config <name>` finds it by name.
"""
