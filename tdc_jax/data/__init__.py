"""Datasets: validated file reading (`io`), the TransCG and ClearPose readers, the Mitsuba renderer of a
synthetic TransCG-layout set (`render`), the grain input pipeline (`pipeline`) and `check` (scan a dataset
for problems). numpy / cv2 / scipy / Mitsuba only: no JAX, so grain workers can pickle everything here.
Submodules are imported on use (`from tdc_jax.data.transcg import TransCG`), keeping Mitsuba and grain
out of processes that do not need them.
"""
