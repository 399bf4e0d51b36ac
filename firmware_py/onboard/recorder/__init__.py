"""The robot's black box: every port's raw bytes, the decoded topics and the events, in
size-rotated MCAP segment files that any MCAP tool opens and that a crash cannot corrupt.

* ``format``: the files' names, the MCAP layout (channels, schemas, metadata), the payloads;
* ``writer``: ``Recorder``, the on-board writer (a chunk per flush on the loop's time, fsync
  on a background thread, rotation, I/O errors counted, never raised);
* ``reader``: ``read_log`` / ``read_segment`` / ``parse_segment``, the records of a log in
  order, a torn tail or a damaged chunk detected, counted (``ReadStats``) and skipped;
* ``legacy``: the reader of the format before MCAP (``.fwrec``), for ``log convert``.
"""
