"""The job spool: a folder holding each job's cloud until it has run and its mesh file until the
job expires (SURFR_SPOOL_DIR, at most SURFR_SPOOL_BYTES).

One sub-folder per job, named by its id: ``upload.<format>`` (the body as it arrives, streamed to
disk within the quota, removed once parsed), ``cloud.npy`` (float64 [P, 3], written by the API
when the job is submitted, removed when it ends) and ``colours.npy`` when the cloud has them,
``result.<format>`` (the mesh, written by whoever ran it) and ``ended`` (an empty marker whose
time is the job's end). With Redis every API
replica and worker shares the folder, so a cloud never travels through Redis as a blob.
Entries of jobs that ended more than SURFR_JOB_RESULT_TTL_S ago, and of jobs that never ended
(a worker lost) once no job could still be running, are removed by :meth:`Spool.sweep`.
"""
from __future__ import annotations

import logging
import os
import re
import shutil
import tempfile
import time
from collections.abc import AsyncIterator
from pathlib import Path

import numpy as np
from starlette.concurrency import run_in_threadpool

from surfr.api.errors import PayloadTooLarge, Saturated
from surfr.api.settings import Settings

log = logging.getLogger("surfr.api")

JOB_ID = re.compile(r"^[0-9a-f]{32}$")
"""A job id: 32 hex digits (a uuid4), the only names the spool makes paths of."""

ENDED = "ended"
CLOUD = "cloud.npy"
COLOURS = "colours.npy"
UPLOAD = "upload"


class Spool:
    """The spool folder of this process's settings."""

    def __init__(self, folder: Path, max_bytes: int, result_ttl_s: float, stale_s: float,
                 retry_after_s: int):
        self.folder = folder
        self.max_bytes = max_bytes
        self.result_ttl_s = result_ttl_s
        self.stale_s = stale_s
        self.retry_after_s = retry_after_s
        folder.mkdir(parents=True, exist_ok=True)

    @classmethod
    def from_settings(cls, settings: Settings) -> Spool:
        folder = settings.spool_dir or Path(tempfile.gettempdir()) / "surfr-spool"
        stale_s = settings.job_queued_ttl_s + settings.job_timeout_s + settings.job_result_ttl_s
        return cls(folder, settings.spool_bytes, settings.job_result_ttl_s, stale_s,
                   settings.retry_after_s)

    def entry(self, job_id: str) -> Path:
        if not JOB_ID.match(job_id):
            raise ValueError(f"not a job id: {job_id!r}")
        return self.folder / job_id

    def _room(self, needed: int) -> None:
        """Saturated (503) unless ``needed`` more bytes fit SURFR_SPOOL_BYTES, once expired
        entries are removed."""
        if self.used_bytes() + needed > self.max_bytes:
            self.sweep()
            if self.used_bytes() + needed > self.max_bytes:
                raise Saturated(self.retry_after_s, "the job spool is full (SURFR_SPOOL_BYTES); "
                                                    "wait for running jobs to end")

    async def receive(self, job_id: str, fmt: str, chunks: AsyncIterator[bytes],
                      declared: int | None, max_bytes: int, setting: str) -> Path:
        """Stream a job's upload to ``upload.<fmt>`` in its entry as it arrives: 413 past
        ``max_bytes`` (``setting`` names it) or past the whole quota, 503 when the spool has
        no room for it now. On any failure the entry is removed."""
        if declared is not None and declared > min(max_bytes, self.max_bytes):
            raise PayloadTooLarge(self._too_large(declared, max_bytes, setting))
        self._room(declared or 0)
        room = self.max_bytes - self.used_bytes()
        entry = self.entry(job_id)
        entry.mkdir()
        path = entry / f"{UPLOAD}.{fmt}"
        written = 0
        try:
            with open(path, "wb") as file:
                async for chunk in chunks:
                    written += len(chunk)
                    if written > min(max_bytes, self.max_bytes):
                        raise PayloadTooLarge(self._too_large(written, max_bytes, setting))
                    if written > room:
                        raise Saturated(self.retry_after_s, "the job spool is full "
                                        "(SURFR_SPOOL_BYTES); wait for running jobs to end")
                    await run_in_threadpool(file.write, chunk)
        except BaseException:
            self.remove(job_id)
            raise
        return path

    def _too_large(self, size: int, max_bytes: int, setting: str) -> str:
        if size > max_bytes:
            return f"the body is over {max_bytes} bytes, the limit of {setting}"
        return (f"the body is over {self.max_bytes} bytes, the whole job spool "
                "(SURFR_SPOOL_BYTES)")

    def put_cloud(self, job_id: str, points: np.ndarray,
                  colours: np.ndarray | None = None) -> None:
        """Spool a job's cloud (and its colours); Saturated (503) when the spool would pass
        SURFR_SPOOL_BYTES even after expired entries are removed. An upload already streamed
        into the entry is removed once the cloud is in."""
        self._room(points.nbytes + (0 if colours is None else colours.nbytes) + 256)
        entry = self.entry(job_id)
        entry.mkdir(exist_ok=True)
        for name, array, dtype in ((CLOUD, points, np.float64), (COLOURS, colours, np.float32)):
            if array is None:
                continue
            partial = entry / f"{name}.partial"
            with open(partial, "wb") as file:
                np.save(file, np.ascontiguousarray(array, dtype=dtype), allow_pickle=False)
            partial.rename(entry / name)
        for upload in entry.glob(f"{UPLOAD}.*"):
            upload.unlink()

    def cloud(self, job_id: str) -> np.ndarray:
        return np.load(self.entry(job_id) / CLOUD, allow_pickle=False)

    def colours(self, job_id: str) -> np.ndarray | None:
        """The job's point colours (float32 [P, 3] in 0..1, memory-mapped: a survey's are read
        in file order as its vertices need them), None when the cloud has none."""
        path = self.entry(job_id) / COLOURS
        return np.load(path, mmap_mode="r", allow_pickle=False) if path.is_file() else None

    def put_result(self, job_id: str, fmt: str, data: bytes) -> None:
        partial = self.entry(job_id) / f"result.{fmt}.partial"
        partial.write_bytes(data)
        partial.rename(self.entry(job_id) / f"result.{fmt}")

    def result(self, job_id: str, fmt: str) -> Path | None:
        """The mesh file of a finished job, or None once it has been removed."""
        path = self.entry(job_id) / f"result.{fmt}"
        return path if path.is_file() else None

    def end(self, job_id: str) -> None:
        """Mark the job ended (the result's time to live starts) and drop its cloud."""
        entry = self.entry(job_id)
        if entry.is_dir():
            (entry / ENDED).touch()
            (entry / CLOUD).unlink(missing_ok=True)
            (entry / COLOURS).unlink(missing_ok=True)

    def remove(self, job_id: str) -> None:
        shutil.rmtree(self.entry(job_id), ignore_errors=True)

    def used_bytes(self) -> int:
        total = 0
        for root, _, files in os.walk(self.folder):
            for name in files:
                try:
                    total += os.stat(os.path.join(root, name)).st_size
                except FileNotFoundError:  # removed meanwhile
                    pass
        return total

    def sweep(self, now: float | None = None) -> int:
        """Remove expired entries; how many were removed."""
        now = time.time() if now is None else now
        removed = 0
        for entry in self.folder.iterdir():
            if not JOB_ID.match(entry.name):
                continue
            try:
                ended = (entry / ENDED).stat().st_mtime
                expired = ended + self.result_ttl_s < now
            except FileNotFoundError:
                try:
                    expired = entry.stat().st_mtime + self.stale_s < now
                except FileNotFoundError:
                    continue
            if expired:
                shutil.rmtree(entry, ignore_errors=True)
                removed += 1
        if removed:
            log.info("removed %d expired job spool entries", removed)
        return removed
