"""Train/validation splits over a list of items (images), all seeded and deterministic.

* image-wise: a random permutation of the images (``image_split``);
* object-wise: whole objects go to one side (``object_split``), given an object id per image;
  without an object-id map, ``consecutive_groups`` approximates objects by runs of consecutive
  image ids (Cornell photographs each object in consecutive poses), documented in docs/data.md;
* k-fold: ``kfold_split`` over images or groups with a fixed seed (fold ``f`` is the validation
  part, the other ``k - 1`` folds train);
* blocks: ``block_split`` cuts the scenes, sorted by id, into ``k`` runs of consecutive ids
  (Cornell photographs each object in consecutive frames, so a block comes close to a set of
  whole objects without an object map); ``test_block`` sets the last scenes apart as a test
  set that neither trains nor validates;
* VMRD: its own ``ImageSets/Main/{trainval,test}.txt`` (see ``vmrd.read_image_set``), or a
  seeded split over scenes (``scene_groups``: all views of one scene on one side).

All functions return ``(train, val)``: sorted int64 index arrays into the item list.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

from graspformer_jax.data.readers.sample import DataError


def _rng(seed: int) -> np.random.Generator:
    return np.random.default_rng(np.random.SeedSequence([int(seed), 0x5EED]))


def _as_sorted(a) -> np.ndarray:
    return np.sort(np.asarray(a, np.int64))


def _group_index(groups) -> tuple[list, np.ndarray]:
    """Unique groups in first-seen order and each item's group number."""
    order: dict = {}
    numbers = np.array([order.setdefault(g, len(order)) for g in groups], np.int64)
    return list(order), numbers


def image_split(n: int, val_fraction: float, seed: int = 0) -> tuple[np.ndarray, np.ndarray]:
    """Random image-wise split of ``n`` items; ``round(val_fraction * n)`` go to validation
    (at least 1 when ``val_fraction > 0`` and ``n > 1``)."""
    if not 0.0 <= val_fraction < 1.0:
        raise ValueError(f"val_fraction must be in [0, 1), got {val_fraction}")
    n_val = int(round(val_fraction * n))
    if val_fraction > 0 and n > 1:
        n_val = min(max(n_val, 1), n - 1)
    perm = _rng(seed).permutation(n)
    return _as_sorted(perm[n_val:]), _as_sorted(perm[:n_val])


def object_split(groups, val_fraction: float, seed: int = 0) -> tuple[np.ndarray, np.ndarray]:
    """Object-wise split: ``groups[i]`` is item ``i``'s object id. Objects are shuffled and
    taken for validation until about ``val_fraction`` of the items are reached (at least one
    object when ``val_fraction > 0`` and there are two or more objects)."""
    if not 0.0 <= val_fraction < 1.0:
        raise ValueError(f"val_fraction must be in [0, 1), got {val_fraction}")
    unique, numbers = _group_index(groups)
    if val_fraction == 0 or len(unique) < 2:
        return np.arange(len(numbers), dtype=np.int64), np.zeros(0, np.int64)
    sizes = np.bincount(numbers, minlength=len(unique))
    target = val_fraction * len(numbers)
    val_groups, taken = [], 0
    for g in _rng(seed).permutation(len(unique)):
        if taken >= target or len(val_groups) == len(unique) - 1:
            break
        # take the object if that brings the count closer to the target (always the first)
        if not val_groups or abs(taken + sizes[g] - target) <= abs(taken - target):
            val_groups.append(g)
            taken += sizes[g]
    is_val = np.isin(numbers, val_groups)
    return np.nonzero(~is_val)[0].astype(np.int64), np.nonzero(is_val)[0].astype(np.int64)


def kfold_split(n_or_groups, k: int, fold: int, seed: int = 0) -> tuple[np.ndarray, np.ndarray]:
    """Fold ``fold`` of a seeded ``k``-fold split. ``n_or_groups`` is an item count
    (image-wise folds) or a sequence of object ids (object-wise folds: whole objects per fold,
    objects dealt round-robin in a seeded order, largest first, to balance the fold sizes)."""
    if k < 2 or not 0 <= fold < k:
        raise ValueError(f"need k >= 2 and 0 <= fold < k, got k={k}, fold={fold}")
    if isinstance(n_or_groups, (int, np.integer)):
        perm = _rng(seed).permutation(int(n_or_groups))
        folds = np.array_split(perm, k)
        val = folds[fold]
        train = np.concatenate([f for i, f in enumerate(folds) if i != fold])
        return _as_sorted(train), _as_sorted(val)
    unique, numbers = _group_index(n_or_groups)
    if len(unique) < k:
        raise ValueError(f"{len(unique)} objects cannot make {k} object-wise folds")
    sizes = np.bincount(numbers, minlength=len(unique))
    order = _rng(seed).permutation(len(unique))
    order = order[np.argsort(-sizes[order], kind="stable")]
    fold_of_group = np.empty(len(unique), np.int64)
    load = np.zeros(k, np.int64)
    for g in order:  # greedy: next object to the lightest fold (ties to the lowest fold)
        f = int(np.argmin(load))
        fold_of_group[g] = f
        load[f] += sizes[g]
    is_val = fold_of_group[numbers] == fold
    return np.nonzero(~is_val)[0].astype(np.int64), np.nonzero(is_val)[0].astype(np.int64)


def consecutive_groups(image_numbers, max_gap: int = 1, max_run: int = 4) -> list[str]:
    """Approximate object ids from image numbers when no object-id map exists: sorted numbers
    whose gap is at most ``max_gap`` form a run, and runs are cut every ``max_run`` images.
    Returns one group label per input (in input order). This only approximates object-wise
    splitting (an object photographed in non-adjacent ids, or two objects in one run, leak)."""
    numbers = np.asarray(image_numbers, np.int64)
    order = np.argsort(numbers, kind="stable")
    labels = np.empty(len(numbers), dtype=object)
    group, run, previous = -1, 0, None
    for i in order:
        if previous is None or numbers[i] - previous > max_gap or run >= max_run:
            group, run = group + 1, 0
        labels[i] = f"run{group:05d}"
        run += 1
        previous = numbers[i]
    return list(labels)


def scene_groups(image_ids, scene_map=None) -> tuple[list[str], str]:
    """One scene id per image id, and where they came from. ``scene_map`` is a file of
    ``<image id> <scene id>`` lines (``#`` comments); it must cover every image. Without one
    every image is its own scene (a scene set such as jacquard_scenes, one view per scene)."""
    ids = [str(i) for i in image_ids]
    if scene_map is None:
        return ids, "one scene per image (no scene map)"
    path = Path(scene_map)
    if not path.is_file():
        raise DataError(f"{path}: scene map file is missing", "bad_map")
    mapping = {}
    for lineno, raw in enumerate(path.read_text().splitlines(), start=1):
        line = raw.split("#", 1)[0].split()
        if not line:
            continue
        if len(line) != 2:
            raise DataError(f"{path}:{lineno}: expected '<image id> <scene id>', got "
                            f"{raw.strip()!r}", "bad_map")
        mapping[line[0]] = line[1]
    missing = [i for i in ids if i not in mapping]
    if missing:
        raise DataError(f"{path}: no scene id for images {missing[:5]}"
                        f"{' ...' if len(missing) > 5 else ''}", "bad_map")
    return [mapping[i] for i in ids], f"scene map {path.name}"


def _scene_blocks(keys) -> tuple[np.ndarray, int]:
    """Each item's scene rank (0..S-1, scenes sorted by key) and the scene count S."""
    unique = sorted(set(keys))
    rank = {key: i for i, key in enumerate(unique)}
    return np.array([rank[key] for key in keys], np.int64), len(unique)


def block_split(keys, k: int, fold: int) -> tuple[np.ndarray, np.ndarray]:
    """Fold ``fold`` of ``k`` blocks of consecutive scenes: ``keys[i]`` is item ``i``'s scene
    key (sortable; items of one key are one scene). The S scenes, sorted, are cut into ``k``
    runs of ``S // k`` or ``S // k + 1`` scenes; block ``fold`` validates, the others train."""
    if k < 2 or not 0 <= fold < k:
        raise ValueError(f"need k >= 2 and 0 <= fold < k, got k={k}, fold={fold}")
    rank, n_scenes = _scene_blocks(keys)
    if n_scenes < k:
        raise ValueError(f"{n_scenes} scenes cannot make {k} blocks")
    bounds = np.linspace(0, n_scenes, k + 1).round().astype(np.int64)  # (k + 1,) scene edges
    is_val = (rank >= bounds[fold]) & (rank < bounds[fold + 1])
    return np.nonzero(~is_val)[0].astype(np.int64), np.nonzero(is_val)[0].astype(np.int64)


def blocks_for_fraction(val_fraction: float) -> int:
    """The block count whose one block is about ``val_fraction`` of the scenes (at least 2)."""
    if not 0.0 < val_fraction < 1.0:
        raise ValueError(f"val_fraction must be in (0, 1) for a block split, got {val_fraction}")
    return max(2, int(round(1.0 / val_fraction)))


def test_block(keys, test_fraction: float) -> tuple[np.ndarray, np.ndarray]:
    """``(kept, test)``: the last ``ceil(test_fraction * S)`` of the S scenes by key are the
    test set (at least one when ``test_fraction > 0``), every item of a scene on one side."""
    if not 0.0 <= test_fraction < 1.0:
        raise ValueError(f"test_fraction must be in [0, 1), got {test_fraction}")
    rank, n_scenes = _scene_blocks(keys)
    n_test = int(np.ceil(test_fraction * n_scenes)) if test_fraction > 0 else 0
    if n_test >= n_scenes and n_scenes:
        raise ValueError(f"test_fraction {test_fraction} leaves none of {n_scenes} scenes "
                         "to train on")
    is_test = rank >= n_scenes - n_test
    return np.nonzero(~is_test)[0].astype(np.int64), np.nonzero(is_test)[0].astype(np.int64)
