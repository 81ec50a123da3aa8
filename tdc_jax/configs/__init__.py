"""The experiments as configs: each module defines `get_config(variant=None) -> TrainConfig`.

Its docstring gives the command that runs it and the result to expect (big_vision's convention).
`tdc-jax train --config NAME[:VARIANT]` loads one; the variants of a config are small changes of it
(the paper's ablations are variants of `clearpose`):

    smoke        the smallest real run (tests, installation check)
    demo         the README's main job on the built-in synthetic set
    transcg      the paper's TransCG recipe
    clearpose    the paper's ClearPose recipe; variants no_injection, no_injection_unet, no_refinement
    pretrained   the network shipped in tdc_jax/pretrained/ (variant v5: render version 8,
                 320x180); variants stage2, v2, v3, v4 (the networks before it; docstring of pretrained.py)
    study        the reproduction study's recipe (experiments/study.py); variants full, no_injection,
                 no_injection_unet, no_refinement (and quick-/test- scales)

Shared cadence fields (logging, checkpoints, validation) live in `common`.
"""
