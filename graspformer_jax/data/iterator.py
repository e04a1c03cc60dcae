"""A NumPy iterator over a shard set: seeded shuffling, fixed-shape batches, exact resume,
background prefetch, process sharding and optional online augmentation.

Batches are dicts of NumPy arrays (``docs/interfaces.md``): ``image`` (B, S, S, 3) uint8,
``grasps`` (B, G, 5) float32 zero padded to G (the manifest's largest count rounded up by
:func:`padded_rows`), ``count`` (B,) int32, ``classes`` / ``instances`` (B, G) int32,
``valid`` (B,) bool (False for padding rows of a padded last batch), ``index`` (B,) int64
global sample index (-1 for padding rows); with ``include_negatives`` also ``negatives``
(B, K, 5) float32 and ``neg_count`` (B,) int32.

Epoch ``e`` visits the samples in the order ``permutation(SeedSequence([seed, e]))``; process
``p`` of ``P`` takes every ``P``-th sample of that order starting at ``p``, so processes are
disjoint and step in lock step. Augmentation draws from ``SeedSequence([seed, e, index])``, so
the stream depends only on ``(seed, epoch, position)`` and ``set_state`` reproduces it exactly.

Online rotation (``rotations`` R > 1, ``data.rotation_mode="online"``): a set written with one
rotation stands for R times as many samples; sample ``i`` is stored sample ``i // R`` turned
by ``(i % R) * 360 / R`` degrees about the centre (``transforms.rotate_image``, the offline
path's own rotation of the resized crop, so the pixels are the same bytes), its grasps, boxes
and negatives moved with it. Where the offline format drops a rotated copy whose grasp
centres all left the image, the online one keeps that copy unrotated. The disk is 1 / R of
the offline format's.
"""

from __future__ import annotations

import contextlib
import dataclasses
import math
import os
import queue
import threading

import numpy as np

from graspformer_jax import geometry
from graspformer_jax.configs import Augment
from graspformer_jax.data import transforms
from graspformer_jax.data.augment import augment_sample
from graspformer_jax.data.shards import BOX_FIELDS, NEGATIVE_FIELDS, ShardError, ShardSet

STATE_VERSION = 1
#: A batch's grasp (and negative) rows are padded to a multiple of this at least the shard
#: set's largest count: sets whose largest counts differ by a few rows (cross-validation folds,
#: other splits, pretraining then training) give batches of one shape, so one compiled train
#: step serves them all. The padded rows are masked out (``count``).
LABEL_ROWS_MULTIPLE = 8


def padded_rows(largest: int) -> int:
    """``largest`` label rows rounded up to a multiple of :data:`LABEL_ROWS_MULTIPLE` (>= 1
    multiple)."""
    return LABEL_ROWS_MULTIPLE * max(1, math.ceil(largest / LABEL_ROWS_MULTIPLE))


class ShardIterator:
    """Iterate batches of a shard set directory ``path`` (see the module docstring).

    ``batch_size`` is per process. ``drop_remainder=True`` drops the incomplete last batch;
    otherwise it is padded (``valid`` False). ``epochs=None`` iterates forever. ``prefetch``
    batches are prepared by a background thread (0: none). ``augment``: None, True, a dict
    or an ``Augment``. ``max_grasps`` overrides the padding G (default: the manifest's
    largest count, rounded up by :func:`padded_rows`).
    ``include_boxes`` adds ``boxes``/``box_count``/``box_classes``/``box_instances`` when the
    shards have them (VMRD). ``include_negatives`` adds ``negatives``/``neg_count`` (Cornell
    ``cneg`` rectangles, moved with the augmentation; zeros for sets without them); a set
    where no part has negatives raises. ``verify`` checks the shard checksums on opening
    (``"lazy"``: each shard when first read; ``False``: never). ``rotations`` > 1: online
    rotation (module docstring), ``num_samples`` is then R times the stored count.
    """

    def __init__(self, path, batch_size: int, *, shuffle: bool = True, seed: int = 0,
                 drop_remainder: bool = True, process_index: int = 0, process_count: int = 1,
                 prefetch: int = 2, augment=None, epochs: int | None = None,
                 max_grasps: int | None = None, include_boxes: bool = False,
                 include_negatives: bool = False, verify: bool | str = True,
                 rotations: int = 1):
        if batch_size < 1:
            raise ValueError(f"batch_size must be >= 1, got {batch_size}")
        if not 0 <= process_index < process_count:
            raise ValueError(f"need 0 <= process_index < process_count, got {process_index}, "
                             f"{process_count}")
        # a directory, or an opened set (a ShardSet or anything that reads like one, such as
        # training.extra_data.MixedShardSet)
        self.shards = ShardSet(path, verify=verify) if isinstance(path, (str, os.PathLike)) \
            else path
        self.batch_size = batch_size
        self.shuffle = shuffle
        self.seed = int(seed)
        self.drop_remainder = drop_remainder
        self.process_index = process_index
        self.process_count = process_count
        self.prefetch = int(prefetch)
        self.augment = Augment.from_any(augment)
        if rotations < 1:
            raise ValueError(f"rotations must be >= 1, got {rotations}")
        self.rotations = int(rotations)
        self.epochs = epochs
        self.max_grasps = (padded_rows(self.shards.max_grasps) if max_grasps is None
                           else int(max_grasps))
        self.include_boxes = include_boxes and self.shards.has_boxes
        self.max_negatives = None
        if include_negatives:
            if not self.shards.has_negatives:
                raise ShardError(f"{self.shards.dir}: the shards hold no negative rectangles "
                                 "(written before they were stored, or not Cornell); "
                                 "re-run the data preparation")
            self.max_negatives = padded_rows(self.shards.max_negatives)
        n = self.num_samples
        if drop_remainder:
            self.per_process = n // process_count
            self.steps_per_epoch = self.per_process // batch_size
        else:
            self.per_process = math.ceil(n / process_count)
            self.steps_per_epoch = math.ceil(self.per_process / batch_size)
        if self.steps_per_epoch == 0:
            raise ValueError(f"{self.shards.dir}: {n} samples give no batch of {batch_size} on "
                             f"each of {process_count} processes with drop_remainder="
                             f"{drop_remainder}")
        self.epoch = 0
        self.position = 0
        self._order_cache: tuple[int, np.ndarray] | None = None
        self._thread: threading.Thread | None = None
        self._queue: queue.Queue | None = None
        self._stop: threading.Event | None = None

    @property
    def num_samples(self) -> int:
        """Samples in an epoch over all processes: the stored ones times ``rotations``."""
        return self.shards.num_samples * self.rotations

    # -- order and batches (pure functions of seed, epoch, position) ---------------------------
    def epoch_order(self, epoch: int) -> np.ndarray:
        """This process's sample indices for ``epoch`` (padded with -1 when not dropping)."""
        cache = self._order_cache  # read once: the prefetch thread may replace it
        if cache is not None and cache[0] == epoch:
            return cache[1]
        n = self.num_samples
        if self.shuffle:
            order = np.random.default_rng(np.random.SeedSequence([self.seed, epoch])).permutation(n)
        else:
            order = np.arange(n)
        own = order[self.process_index:: self.process_count][: self.per_process]
        total = self.steps_per_epoch * self.batch_size
        if len(own) < total:
            own = np.concatenate([own, np.full(total - len(own), -1, own.dtype)])
        own = own[:total].astype(np.int64)
        self._order_cache = (epoch, own)
        return own

    def batch_at(self, epoch: int, position: int) -> dict:
        """The batch number ``position`` of ``epoch`` (no state change)."""
        idx = self.epoch_order(epoch)[position * self.batch_size: (position + 1) * self.batch_size]
        valid = idx >= 0
        stored = np.where(valid, idx, 0) // self.rotations
        batch = self.shards.gather(stored, max_grasps=self.max_grasps,
                                   with_boxes=self.include_boxes,
                                   max_negatives=self.max_negatives)
        if self.rotations > 1:
            self._rotate_batch(batch, idx, valid)
        if self.augment is not None:
            self._augment_batch(batch, idx, valid, epoch)
        if not valid.all():
            for value in batch.values():
                value[~valid] = 0
        out = {k: batch[k] for k in ("image", "grasps", "count", "classes", "instances")}
        if self.include_boxes:
            out.update({k: batch[k] for k in BOX_FIELDS})
        if self.max_negatives is not None:
            out.update({k: batch[k] for k in NEGATIVE_FIELDS})
        out["valid"] = valid
        out["index"] = idx
        return out

    def _rotate_batch(self, batch: dict, idx: np.ndarray, valid: np.ndarray) -> None:
        """Online rotation: turn row ``r`` by ``(idx[r] % R) * 360 / R`` degrees in place."""
        size = batch["image"].shape[1]
        for row in np.nonzero(valid & (idx % self.rotations != 0))[0]:
            degrees = float(idx[row] % self.rotations) * 360.0 / self.rotations
            matrix = transforms.rotation_matrix(degrees, size)
            n = int(batch["count"][row])
            moved = geometry.transform_grasps(batch["grasps"][row, :n].astype(np.float64), matrix)
            keep = transforms.centres_inside(moved, size)
            if not keep.any():
                continue  # as the augmentation: the copy stays unrotated
            batch["image"][row] = transforms.rotate_image(batch["image"][row], degrees)
            _set_rows(batch, row, {"grasps": moved[keep],
                                   "classes": batch["classes"][row, :n][keep],
                                   "instances": batch["instances"][row, :n][keep]}, "count")
            if "boxes" in batch and batch["box_count"][row]:
                m = int(batch["box_count"][row])
                boxes, box_keep = transforms.transform_boxes(batch["boxes"][row, :m], matrix,
                                                             size)
                _set_rows(batch, row, {"boxes": boxes[box_keep],
                                       "box_classes": batch["box_classes"][row, :m][box_keep],
                                       "box_instances": batch["box_instances"][row, :m][box_keep]},
                          "box_count")
            if "negatives" in batch and batch["neg_count"][row]:
                k = int(batch["neg_count"][row])
                negatives = geometry.transform_grasps(
                    batch["negatives"][row, :k].astype(np.float64), matrix)
                _set_rows(batch, row, {"negatives": negatives[transforms.centres_inside(
                    negatives, size)]}, "neg_count")

    def _augment_batch(self, batch: dict, idx: np.ndarray, valid: np.ndarray, epoch: int) -> None:
        g = self.max_grasps
        for row in np.nonzero(valid)[0]:
            rng = np.random.default_rng(np.random.SeedSequence([self.seed, epoch, int(idx[row]),
                                                                0xA06]))
            n = int(batch["count"][row])
            negatives = None
            if self.max_negatives is not None:
                negatives = batch["negatives"][row, :batch["neg_count"][row]].astype(np.float64)
            image, grasps, classes, instances, negatives = augment_sample(
                batch["image"][row], batch["grasps"][row, :n].astype(np.float64),
                batch["classes"][row, :n], batch["instances"][row, :n], self.augment, rng,
                negatives=negatives)
            if negatives is not None:
                batch["negatives"][row] = 0
                batch["negatives"][row, :len(negatives)] = negatives
                batch["neg_count"][row] = len(negatives)
            batch["image"][row] = image
            k = len(grasps)
            batch["count"][row] = k
            batch["grasps"][row] = 0
            batch["grasps"][row, :k] = grasps
            for name, values in (("classes", classes), ("instances", instances)):
                row_values = np.zeros(g, np.int32)
                row_values[:k] = values
                batch[name][row] = row_values

    # -- iteration ------------------------------------------------------------------------------
    def _positions(self, epoch: int, position: int):
        while self.epochs is None or epoch < self.epochs:
            yield epoch, position
            position += 1
            if position == self.steps_per_epoch:
                epoch, position = epoch + 1, 0

    def _producer(self, start: tuple, q: queue.Queue, stop: threading.Event) -> None:
        try:
            for e, p in self._positions(*start):
                item = (e, p, self.batch_at(e, p))
                while not stop.is_set():
                    try:
                        q.put(item, timeout=0.1)
                        break
                    except queue.Full:
                        continue
                if stop.is_set():
                    return
            q.put(StopIteration)
        except BaseException as err:  # forwarded to the consumer
            q.put(err)

    def _start(self) -> None:
        self._stop = threading.Event()
        self._queue = queue.Queue(maxsize=max(1, self.prefetch))
        self._thread = threading.Thread(target=self._producer, daemon=True,
                                        args=((self.epoch, self.position), self._queue,
                                              self._stop), name="ShardIterator-prefetch")
        self._thread.start()

    def __iter__(self):
        return self

    def __next__(self) -> dict:
        if self.epochs is not None and self.epoch >= self.epochs:
            raise StopIteration
        if self.prefetch <= 0:
            batch = self.batch_at(self.epoch, self.position)
            self._advance()
            return batch
        if self._thread is None:
            self._start()
        item = self._queue.get()
        if item is StopIteration:
            self.close()
            raise StopIteration
        if isinstance(item, BaseException):
            self.close()
            raise item
        e, p, batch = item
        assert (e, p) == (self.epoch, self.position), "prefetch out of step"
        self._advance()
        return batch

    def _advance(self) -> None:
        self.position += 1
        if self.position == self.steps_per_epoch:
            self.epoch, self.position = self.epoch + 1, 0

    def close(self) -> None:
        """Stop the prefetch thread (a later ``next`` restarts it)."""
        if self._thread is not None:
            self._stop.set()
            while self._thread.is_alive():
                try:
                    self._queue.get_nowait()
                except queue.Empty:
                    self._thread.join(timeout=0.05)
            self._thread = None
            self._queue = None

    def __del__(self):
        with contextlib.suppress(Exception):
            self.close()

    # -- state ---------------------------------------------------------------------------------
    def get_state(self) -> dict:
        """JSON-able state: the next batch to be returned is ``(epoch, position)``."""
        return {"version": STATE_VERSION, "epoch": self.epoch, "position": self.position,
                "seed": self.seed, "shuffle": self.shuffle, "batch_size": self.batch_size,
                "num_samples": self.num_samples, "rotations": self.rotations,
                "process_index": self.process_index,
                "process_count": self.process_count, "drop_remainder": self.drop_remainder,
                "augment": None if self.augment is None else dataclasses.asdict(self.augment)}

    def set_state(self, state: dict) -> None:
        """Continue from a ``get_state()`` dict; it must come from the same data and settings
        (checked: seed, batch size, sample count, process layout), else ValueError."""
        mismatched = [k for k in ("seed", "batch_size", "num_samples", "process_index",
                                  "process_count", "drop_remainder", "shuffle", "rotations")
                      if k in state and state[k] != self.get_state()[k]]
        if mismatched:
            raise ValueError("iterator state does not match this iterator: " + ", ".join(
                f"{k} {state[k]!r} != {self.get_state()[k]!r}" for k in mismatched))
        position = int(state["position"])
        if not 0 <= position < self.steps_per_epoch:
            raise ValueError(f"iterator state position {position} outside [0, "
                             f"{self.steps_per_epoch})")
        self.close()
        self.epoch = int(state["epoch"])
        self.position = position


def _set_rows(batch: dict, row: int, values: dict, count_key: str) -> None:
    """Write padded per-row fields (``values``: name -> (k, ...) array) and their count."""
    k = len(next(iter(values.values())))
    for name, value in values.items():
        batch[name][row] = 0
        batch[name][row, :k] = value
    batch[count_key][row] = k
