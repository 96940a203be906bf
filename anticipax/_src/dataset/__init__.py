"""Datasets of responses: generated in batch, written in shards, resumable, loadable with numpy.

:func:`generate` draws ``n`` threats from a :class:`~anticipax.sampler.Sampler` and writes each
one's response. The work runs in one compiled program of ``lanes`` responses per device (the
sampler's draw and :func:`~anticipax.respond.respond` under ``vmap``), compiled for every local
device, its calls dealt to the devices in turn and run on them at once, a chunk of calls at a
time, so memory does not grow with ``n``. Sample ``i`` always sits in lane ``i % lanes`` of a call of the
same program: its bytes are the same with 1 or 2 devices, any chunk size, any split into shards
or machines, and after a resume. (XLA's CPU code for a batched program depends on the batch's
shape, and the response's thresholds can turn last-bit differences into different responses: the
lanes are part of a dataset's identity, the chunks are not.)

A dataset is a folder::

    dataset.json          what it is: format, n, shard size, lanes, sampler, versions, arrays
    context.npz           the character and the clip (an anticipax archive)
    shard-00000.npz       samples 0 .. shard_size-1, one array per field (numpy.load reads it)
    shard-00000.sha256    its checksum, as sha256sum writes it (written after the shard: a shard
                          with its checksum is finished)
    ...
    manifest.jsonl        written when every shard is there: one line per shard (file,
                          checksum, samples), then one per sample (threat, drawn values, sampled
                          parameters, metrics, solver outcomes)

Every file is written to a temporary name and renamed. A run that stops, however it stops, is
resumed by running it again: finished shards are checked against their checksums and kept,
unfinished ones are redone, and the result is byte-identical to an uninterrupted run. Corrupt
shards stop the run with their names (``repair=True`` sets them aside as ``*.corrupt`` and
redoes them); files that are not the dataset's are reported and left alone.

Per sample, a shard holds (``W`` frames of the response window from ``window_start``):
``index``; ``threat/*`` (:class:`~anticipax.threat.Threat`); ``drawn/*`` (what the sampler drew);
``params/*`` (every :class:`~anticipax.rules.RuleParams` field); ``timeline/*``;
``features/*`` (a few of the threat's features); ``metrics/*``
(:class:`~anticipax.metrics.Metrics`); ``root_positions (W, 3)`` and ``rotations (W, J, 4)``
(the response's motion in the window), ``root_shift_m (3,)``, ``resume_delay_s``, ``com_m (W, 3)``, ``margin_m
(W,)``, ``planted (W,)``, and ``solver/*`` per frame (converged, steps, COM error).
:meth:`Dataset.motion` rebuilds a sample's whole motion from these and the clip.
"""

from .layout import DatasetError, FORMAT, shard_name
from .program import DEFAULT_LANES
from .reader import Dataset, load_dataset
from .run import Report, generate

__all__ = ["generate", "load_dataset", "Dataset", "DatasetError",
           "Report", "FORMAT", "DEFAULT_LANES", "shard_name"]
