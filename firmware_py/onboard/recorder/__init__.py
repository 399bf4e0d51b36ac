"""The robot's black box: every port's raw bytes, the decoded topics and the events, in
append-only, checksummed, size-rotated segment files that a crash cannot corrupt.

* ``format``: the files' names, the record layout (version 1), its kinds, CRCs and payloads;
* ``writer``: ``Recorder``, the on-board writer (buffered, flushed and fdatasynced on the
  loop's time, fsync on a background thread, rotation, I/O errors counted, never raised);
* ``reader``: ``read_log`` / ``read_segment`` / ``parse_segment``, the records of a log in
  order, a torn tail or a corrupt record detected, counted (``ReadStats``) and skipped.
"""
