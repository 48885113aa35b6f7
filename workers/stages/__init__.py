"""The stages of a chunk's pipeline, in one registry: noise, ground, DSM, DTM, CHM, morphology.

A job lists its stages as data (``[[stages]] type = "ground" method = "smrf"``); the
pipeline calls them in order. Adding a stage is one module defining a :class:`Stage`
subclass, decorated with :func:`register` (README, "Stages").
"""
from .base import Grid, Layer, Stage
from .plan import chained_reaches, order_problems, required_buffer, splittable, split_quantum, stage_windows
from .registry import (StageRegistryError, describe, make_stage, product_types, register, stage_class, stage_types,
                       unregister)

__all__ = ["Grid", "Layer", "Stage", "StageRegistryError", "chained_reaches", "describe", "make_stage",
           "order_problems", "product_types", "register", "required_buffer", "split_quantum", "splittable", "stage_class", "stage_types",
           "stage_windows",
           "unregister"]
