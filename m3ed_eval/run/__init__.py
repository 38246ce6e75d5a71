"""The parts of one evaluation run that `pipeline.run_evaluation` puts in sequence: the rays sampled,
the scan stream on its prefetch thread, the noise passes and their worker threads, and the run's files.

`sampling` (rays), `stream` (ScanStream), `prefetch` (Prefetcher), `noise_pass` (NoisePass),
`workers` (PassWorker), `outputs` (RunOutputs: writers, spools, disk room, summary).
"""

from .noise_pass import NoisePass, PassState
from .outputs import RunOutputs, config_document
from .prefetch import Prefetcher
from .sampling import SampledRays, beam_candidates, no_return_rays, sample_rays
from .stream import ScanStream, describe_skips

__all__ = [
    "NoisePass",
    "PassState",
    "Prefetcher",
    "RunOutputs",
    "SampledRays",
    "ScanStream",
    "beam_candidates",
    "config_document",
    "describe_skips",
    "no_return_rays",
    "sample_rays",
]
