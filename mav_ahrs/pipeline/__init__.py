"""The one sample path (mav_ahrs/pipeline/path.py), its output clock, and the batch helper over it."""

from mav_ahrs.pipeline.clock import SampleClock
from mav_ahrs.pipeline.path import OutputHandler, SamplePipeline, SiteHooks, Taps

__all__ = ["OutputHandler", "SampleClock", "SamplePipeline", "SiteHooks", "Taps"]
