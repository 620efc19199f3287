"""Spaces and their versions on disk, indexed in SQLite. No pickle anywhere.

The store does not know how a scene is serialised: the pipeline writes its files (volume,
PLY + GLB mesh, memory-mappable ``.npy`` per-vertex arrays, ``objects.json``, ...) into a
folder the store gives it and hands over a manifest dict (and the object records, unless it
wrote ``objects.json`` itself); the store checks the records, indexes them and makes the
folder a version.

Layout of the data directory (:func:`resolve_data_dir`)::

    insitu.sqlite              index: spaces, versions, objects, labels, jobs (WAL journal)
    .insitu/locks/<space>.lock per-space lock (serialises writes to one space)
    .insitu/owners/<token>.lock held by each open Store; a free one means that store is gone
    .insitu/trash/<token>-...  deleted spaces and versions on their way out
    <space>/space.json         name, description, creation time
    <space>/.staging/<token>-<uuid>/   versions being written (invisible)
    <space>/v000/manifest.json objects.json <the pipeline's files>
    <space>/v001/ ...

Writing a version: files into staging, fsync, then under the space lock take the next number
(never reused, even after a deletion), write ``manifest.json``, rename the folder to
``vNNN`` (atomic), fsync the space folder, and insert version and object rows in one
transaction. Deleting: one transaction removes the rows and renames the folder into the trash
(renamed back if the transaction fails), then the trash entry is removed.

Recovery (every :class:`Store` open, or :meth:`Store.recover`), under each space's lock:

- staging folders and trash entries whose owner token is not held by a live store are
  removed (a writer killed mid-version leaves nothing visible);
- a ``vNNN`` folder without a row is *registered* if its ``manifest.json`` and
  ``objects.json`` are complete and name this space and number: only a finished rename
  makes such a folder, so it is a version whose commit was cut off. Anything else there is
  left alone and reported (``RecoveryReport.ignored``), never deleted;
- a row whose folder is missing is dropped (with its objects and labels); a space row
  whose folder is missing likewise; a space folder with a valid ``space.json`` but no row is
  registered with its versions (so the index can be rebuilt from the folders, except for
  labels and jobs, which live only in SQLite);
- jobs left ``queued`` or ``running`` by a store that is gone become ``failed`` with error
  ``"interrupted (server stopped)"``; jobs of live stores (another process) are untouched.

``objects.json`` is a JSON list of records with at least the fields in
:data:`OBJECT_FIELDS`. Objects in SQLite are the current state (renames, flags via
:meth:`Store.update_object`); the folder's ``objects.json`` keeps them as captured.
"""

from insitu.store._activity import INTERRUPTED
from insitu.store._recovery import RecoveryReport
from insitu.store._versions import VersionDraft
from insitu.store.objects import REQUIRED as OBJECT_FIELDS
from insitu.store.paths import DATA_ENV, check_space_name, resolve_data_dir
from insitu.store.records import JOB_STATES, Job, JobState, Label, Space, Version
from insitu.store.store import Store

__all__ = [
    "DATA_ENV",
    "INTERRUPTED",
    "JOB_STATES",
    "OBJECT_FIELDS",
    "Job",
    "JobState",
    "Label",
    "RecoveryReport",
    "Space",
    "Store",
    "Version",
    "VersionDraft",
    "check_space_name",
    "resolve_data_dir",
]
