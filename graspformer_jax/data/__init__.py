"""The data pipeline, in the order an image travels:

``readers/`` (a Cornell, VMRD or Jacquard folder -> ``Sample`` records) -> ``splits.py``
(train / validation) -> ``transforms.py`` (label-free crop, resize, rotation) -> ``shards.py``
(write and read shard sets) -> ``iterator.py`` (batches, with ``augment.py``'s online
augmentation). ``prepare.py`` runs the offline part: a dataset folder -> shard sets.
"""
