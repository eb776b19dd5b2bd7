"""The tiles of one job's scene refined by every worker on the queue, not by the one that took
the job: a board in Redis lists the round's tiles, any worker claims one at a time for a lease,
and writes the tile's refined level back.

A tile's level depends on that tile alone (``surfr.scene.mesh.refine_tile``), so whoever refines
it, in whatever order, the job's mesh has the same bytes. The worker that took the job posts each
round, refines tiles itself like any helper, puts back tiles whose claim ran out (a helper killed
mid-tile) and assembles the mesh. Once every level is refined, the tiles' pieces are extracted
(and coloured) the same way, on a second board, and the job's worker joins them. Helpers are RQ
jobs (``surfr.api.worker.rq_tile_help``) put at the front of the queue for the workers that are there; one
that starts after the board closed returns at once.
"""
from __future__ import annotations

import dataclasses
import logging
import time
from collections.abc import Callable
from dataclasses import dataclass

import numpy as np
from redis import Redis

from surfr.options import MeshOptions
from surfr.scene.colours import PieceColours
from surfr.scene.levels import StoredLevels, level_bytes, planes_of_tiles
from surfr.scene.mesh import RefineRound, refine_tile, scene_meshing
from surfr.scene.pieces import ExtractRound, extract_piece, piece_bytes
from surfr.scene.plan import TileIndex, tile_resolution
from surfr.scene.tiles import TiledEncoding, TileFields, TileValues
from surfr.timing import StageTimer

log = logging.getLogger("surfr.jobs")

POLL_S = 0.05
"""How often a worker with nothing to take looks at the board again."""


def tile_key(tile: TileIndex) -> str:
    return ",".join(str(int(i)) for i in tile)


def key_tile(key: bytes | str) -> TileIndex:
    text = key.decode() if isinstance(key, bytes) else key
    return tuple(int(i) for i in text.split(","))  # type: ignore[return-value]


class TileBoard:
    """One job's tile work in Redis: the tiles to take, their claims (worker and deadline), the
    levels refined and who refined each; every key expires ``ttl_s`` after its last write."""

    def __init__(self, redis: Redis, job_id: str, resolution: int, ttl_s: int,
                 phase: str = "levels"):
        self.redis, self.ttl_s = redis, ttl_s
        self.job_id, self.resolution = job_id, resolution
        base = f"surfr:tiles:{job_id}:{resolution}"
        self.open_key = f"{base}:open"  # one for the job: helpers stop when it goes
        if phase != "levels":
            base = f"{base}:{phase}"
        self.todo, self.claims, self.done = f"{base}:todo", f"{base}:claims", f"{base}:done"
        self.by = f"{base}:by"

    def pieces(self) -> TileBoard:
        """The job's board of the tiles whose pieces are to be extracted (after the levels)."""
        return TileBoard(self.redis, self.job_id, self.resolution, self.ttl_s, "pieces")

    def _touch(self, pipe) -> None:
        for key in (self.todo, self.claims, self.done, self.by):
            pipe.expire(key, self.ttl_s)

    def open(self, lease_s: float) -> None:
        """Mark the board open for ``lease_s`` (renewed while the job's worker is alive)."""
        self.redis.set(self.open_key, b"1", px=int(lease_s * 1000))

    def is_open(self) -> bool:
        return bool(self.redis.exists(self.open_key))

    def forget(self) -> None:
        self.redis.delete(self.open_key, self.todo, self.claims, self.done, self.by)

    def post(self, tiles: list[TileIndex]) -> None:
        """Put the tiles not yet refined on the board."""
        done = self.redis.hkeys(self.done)
        known = {key_tile(k) for k in done}
        todo = [tile_key(t) for t in tiles if t not in known]
        if todo:
            with self.redis.pipeline() as pipe:
                pipe.rpush(self.todo, *todo)
                self._touch(pipe)
                pipe.execute()

    def take(self, worker: str, lease_s: float) -> TileIndex | None:
        """The next tile on the board, claimed by ``worker`` for ``lease_s``; None: none left."""
        key = self.redis.lpop(self.todo)
        if key is None:
            return None
        self.redis.hset(self.claims, key, f"{worker} {time.time() + lease_s:.3f}")
        return key_tile(key)

    def finish(self, tile: TileIndex, worker: str, data: bytes) -> None:
        key = tile_key(tile)
        with self.redis.pipeline() as pipe:
            pipe.hset(self.done, key, data)
            pipe.hset(self.by, key, worker)
            pipe.hdel(self.claims, key)
            self._touch(pipe)
            pipe.execute()

    def finished(self, tiles: list[TileIndex]) -> set[TileIndex]:
        """The tiles of ``tiles`` refined (whether each is there: the levels stay in Redis)."""
        with self.redis.pipeline() as pipe:
            for tile in tiles:
                pipe.hexists(self.done, tile_key(tile))
            present = pipe.execute()
        return {tile for tile, there in zip(tiles, present) if there}

    def put_back_lost(self, tiles: list[TileIndex],
                      refined: set[TileIndex] | None = None) -> int:
        """Tiles of ``tiles`` neither refined (``refined``, when the caller has just read it),
        nor on the board, nor claimed within their lease (their worker was killed, or lost the
        tile between taking and claiming it) go back on the board; how many."""
        done = self.finished(tiles) if refined is None else refined
        waiting = {key_tile(k) for k in self.redis.lrange(self.todo, 0, -1)}
        claims = {key_tile(k): float(v.split()[-1])
                  for k, v in ((k, v.decode()) for k, v in self.redis.hgetall(self.claims).items())}
        now = time.time()
        lost = [t for t in tiles if t not in done and t not in waiting
                and claims.get(t, 0.0) < now]
        if lost:
            for tile in lost:
                log.info("tile %s lost by its worker: back on the board", tile)
            self.redis.hdel(self.claims, *[tile_key(t) for t in lost])
            self.redis.rpush(self.todo, *[tile_key(t) for t in lost])
        return len(lost)

    def all_done(self) -> dict[TileIndex, bytes]:
        """Every tile's stored result."""
        return {key_tile(k): v for k, v in self.redis.hgetall(self.done).items()}

    def levels(self, tiles: list[TileIndex]) -> dict[TileIndex, bytes]:
        values = self.redis.hmget(self.done, [tile_key(t) for t in tiles]) if tiles else []
        return {t: v for t, v in zip(tiles, values) if v is not None}

    def tiles_by_worker(self) -> dict[str, int]:
        counts: dict[str, int] = {}
        for name in self.redis.hvals(self.by):
            counts[name.decode()] = counts.get(name.decode(), 0) + 1
        return counts

    def refined(self) -> int:
        return int(self.redis.hlen(self.done))


@dataclass(frozen=True)
class TileHelp:
    """What a helper needs to refine a job's tiles: where the cloud is and how it is meshed."""

    job_id: str
    cloud_id: str
    resolution: int
    meshing: MeshOptions
    lease_s: float
    ttl_s: int


class TileRefiner:
    """Refines tiles of one tiled encoding on this worker, values decoded afresh (no cache:
    the same values whoever refines the tile)."""

    def __init__(self, engine, tiled: TiledEncoding, resolution: int, meshing: MeshOptions):
        self.tiled = dataclasses.replace(tiled, values=TileValues())
        self.resolution = tile_resolution(resolution)
        self.options = scene_meshing(meshing)
        self.timer = StageTimer()
        self.fields = TileFields(engine, self.tiled, self.timer)

    def __call__(self, tile: TileIndex) -> bytes:
        level = refine_tile(self.fields, tile, self.resolution, self.options, self.timer)
        self.tiled.values.pop(tile, None)  # a tile is refined once: keep no values
        self.fields.fields.pop(tile, None)
        self.tiled.release_encoding(tile)  # nor its encoding
        return level_bytes(level)


class TileExtractor:
    """Extracts pieces of one tiled encoding on this worker from the levels on the job's board
    (read once, when the first piece is asked for: every level is refined by then)."""

    def __init__(self, board: TileBoard, tiled: TiledEncoding, resolution: int,
                 meshing: MeshOptions, colour: PieceColours | None = None):
        self.board, self.tiled, self.colour = board, tiled, colour
        self.resolution = tile_resolution(resolution)
        self.options = scene_meshing(meshing)
        self.levels: StoredLevels | None = None
        self.timer = StageTimer()

    def release(self) -> None:
        """Let go of the levels and the colours' row index (read again if a piece comes back)."""
        self.levels = None
        if self.colour is not None:
            self.colour.release()

    def __call__(self, tile: TileIndex) -> bytes:
        plan = self.tiled.plan
        with self.timer.stage("marching_cubes"):
            if self.levels is None:
                self.levels = StoredLevels(plan, self.resolution, self.options,
                                           planes_of_tiles(plan))
                for done, data in sorted(self.board.all_done().items()):
                    self.levels.put(done, data)
            piece = extract_piece(self.levels, tile, plan, self.resolution, self.options,
                                  self.colour)
        return piece_bytes(piece)


def work_boards(boards: list[tuple[TileBoard, Callable[[TileIndex], bytes]]], worker: str,
                lease_s: float, keep_going: Callable[[], bool]) -> int:
    """Take and do tiles from the boards (the first with work) while ``keep_going()``; the
    number done."""
    done = 0
    while keep_going():
        for board, work in boards:
            tile = board.take(worker, lease_s)
            if tile is not None:
                board.finish(tile, worker, work(tile))
                done += 1
                break
        else:
            time.sleep(POLL_S)
    return done


def run_round(board: TileBoard, work: Callable[[TileIndex], bytes], tiles: list[TileIndex],
              worker: str, lease_s: float, report: Callable[[], None] = lambda: None,
              idle: Callable[[], None] = lambda: None) -> dict[TileIndex, bytes]:
    """The job's worker's side of one round on ``board``: post ``tiles``, do them like any
    helper, put back lost ones, and return their results once all are on the board; ``idle``
    is called when the board has nothing left to take."""
    board.open(3 * lease_s)
    board.post(tiles)
    while True:
        board.open(3 * lease_s)
        tile = board.take(worker, lease_s)
        if tile is not None:
            board.finish(tile, worker, work(tile))
        else:
            idle()
            finished = board.finished(tiles)
            if len(finished) == len(tiles):
                break
            board.put_back_lost(tiles, finished)
            time.sleep(POLL_S)
        report()
    report()
    stored = board.levels(tiles)
    for tile in tiles:  # evicted from Redis meanwhile: done here
        if tile not in stored:
            stored[tile] = work(tile)
    return stored


def shared_rounds(board: TileBoard, refiner: TileRefiner, worker: str, lease_s: float,
                  progress: Callable[[int, int, dict[str, int]], None]) -> RefineRound:
    """The job's worker's way of refining a round: :func:`run_round` on the levels' board."""
    seen_total = [0]

    def refine_round(tiles: list[TileIndex]) -> dict[TileIndex, bytes]:
        seen_total[0] += len(tiles)
        reported = [-1]

        def report() -> None:  # idle polls that saw nothing new report nothing
            refined = board.refined()
            if refined != reported[0]:
                progress(refined, seen_total[0], board.tiles_by_worker())
                reported[0] = refined

        return run_round(board, refiner, tiles, worker, lease_s, report)

    return refine_round


def shared_extraction(board: TileBoard, extractor: TileExtractor, worker: str,
                      lease_s: float) -> ExtractRound:
    """The job's worker's way of extracting the pieces: :func:`run_round` on the pieces'
    board, which the helpers take from once the levels' board is empty."""
    def extract_round(tiles: list[TileIndex]) -> dict[TileIndex, bytes]:
        try:  # the levels' memory goes to the pieces and the join
            return run_round(board.pieces(), extractor, tiles, worker, lease_s,
                             idle=extractor.release)
        finally:
            extractor.release()

    return extract_round


def help_with_tiles(help_spec: TileHelp, engine, tiled: TiledEncoding, redis: Redis,
                    worker: str, colours: np.ndarray | None = None) -> int:
    """A helper's work: refine the job's tiles and extract their pieces (coloured from
    ``colours``, if any) until its board closes, or until it has been left open and empty past
    the lease by a job's worker that is gone; tiles refined and pieces extracted."""
    board = TileBoard(redis, help_spec.job_id, tile_resolution(help_spec.resolution),
                      help_spec.ttl_s)
    refiner = TileRefiner(engine, tiled, help_spec.resolution, help_spec.meshing)
    colour = None if colours is None else PieceColours(tiled, colours, engine.workers)
    extractor = TileExtractor(board, tiled, help_spec.resolution, help_spec.meshing, colour)
    done = work_boards([(board, refiner), (board.pieces(), extractor)], worker,
                       help_spec.lease_s, board.is_open)
    seconds = {**refiner.timer.as_dict(), **extractor.timer.as_dict()}
    if colour is not None:
        seconds["colour"] = colour.seconds
    log.info("helped job %s with %d tiles and pieces: %s", help_spec.job_id, done,
             {stage: round(value, 3) for stage, value in seconds.items()})
    return done
