"""The per-query pipeline: ``Localizer.localize`` (one query) against a built database (``inloc.build``).

Data flow per query (paper sec. 4): global descriptor -> top-k shortlist (retrieval) -> dense coarse-to-fine
matching + homography verification of every shortlisted image -> re-rank (retrieval score + inliers) ->
top-n -> one P3P-LO-RANSAC per candidate -> DensePV score per candidate pose -> best pose -> acceptance rule
-> ``LocalizationResult`` (localized | rejected | failed) holding every stage's evidence. The shortlist is
searched in stages (``inloc.search.ProgressiveSearch``: its head first). Many queries: ``inloc.batch``.
"""

from __future__ import annotations

import copy
import time
import traceback
from pathlib import Path
from typing import Sequence

import numpy as np

from .batch import localize_batch
from .build import cnn_input, describe_image, load_cnn
from .config import Config, get_config
from .datasets.model import DatabaseImage, Dataset, Query
from .datasets.source import load_source
from .errors import InLocError
from .geometry import Camera, Pose
from .matching.coarse_cache import CoarseCellsCache
from .matching.coarse_to_fine import (
    CoarseCells,
    Matches,
    coarse_cell_matches,
    coarse_mutual_nn_many,
    match_coarse_to_fine,
)
from .matching.homography import inlier_matches, rerank, verify
from .pose.pnp import PoseEstimate, estimate_pose, estimate_pose_points
from .querystate import QueryState, StageTimer
from .results import CandidateResult, LocalizationResult
from .retrieval import open_global_describer
from .retrieval.index import GlobalIndex
from .runlog import RETRY
from .search import ProgressiveSearch
from .store import Store
from .threads import pin_library_threads, pin_this_thread, thread_map
from .verify.acceptance import Decision, decide
from .verify.points import CandidatePoints
from .verify.pv import dedup_poses, verify_candidates
from .verify.render import render_camera


class _QueryProblem(Exception):
    """An InLocError of reading the query itself (``args[0]``): its failure record is final."""


class Localizer:
    """Localize query images against a built database (``build_database``)."""

    def __init__(self, db_dir: str | Path, config: Config | str | None = None, dataset: Dataset | None = None) -> None:
        self.store = Store(db_dir)
        self.store.require_complete()
        built = self.store.read_config()
        cfg = built if config is None else (get_config(config) if isinstance(config, str) else config)
        # Feature settings are fixed at build time: always use the built ones (in a new Config: the
        # caller's object is never modified).
        cfg = cfg.replace(**built.build_settings())
        self.config = cfg
        if dataset is None:
            dataset = load_source(self.store.read_source())
        self.dataset = dataset
        self.names = [r["name"] for r in self.store.read_names()]
        by_name = dataset.db_by_name()
        missing = [n for n in self.names if n not in by_name]
        if missing:
            raise InLocError(
                f"{len(missing)} database images of the store are not in the dataset (first: {missing[0]})",
                self.store.root,
            )
        self.db = [by_name[n] for n in self.names]
        self.floors = np.array([d.floor for d in self.db])
        self.cnn = load_cnn(cfg)
        if self.cnn is not None:
            self.store.check_weights(self.cnn.source)
        self.describer = open_global_describer(cfg, self.store.describer_path, self.cnn)
        self.index = GlobalIndex.load(self.store.index_path)
        self._points = CandidatePoints(
            dataset.scans, self.db, cfg.pv, stored=self.store.read_points, stored_cells=self.store.read_cells
        )
        self._coarse = CoarseCellsCache()
        if cfg.pin_library_threads:
            pin_library_threads()

    def close(self) -> None:
        """Close the store's open files (also on leaving a ``with Localizer(...) as loc:`` block)."""
        self.store.close()

    def __enter__(self) -> "Localizer":
        return self

    def __exit__(self, *exc) -> None:
        self.close()

    def points_for(
        self, db_image: DatabaseImage, pose: Pose | None, camera: Camera | None = None
    ) -> tuple[np.ndarray, np.ndarray]:
        """The coloured points DensePV renders for a candidate (config ``pv.point_source``); with the render
        ``camera``, only those that can appear in its image (``pv.cull_grid``)."""
        return self._points(db_image, pose, camera)

    def search(self, global_descriptor: np.ndarray, floor: str | None = None) -> tuple[np.ndarray, np.ndarray]:
        """Top-k database indices and retrieval scores for a query's global descriptor (``floor``, or the
        config's ``retrieval.restrict_to_floor``, restricts the search to that floor)."""
        floor = floor or self.config.retrieval.restrict_to_floor
        allowed = None if floor is None else (self.floors == floor)
        idx, scores = self.index.search(
            global_descriptor, min(self.config.retrieval.top_k, len(self.db)), allowed=allowed
        )
        idx, scores = np.asarray(idx).ravel(), np.asarray(scores).ravel()
        keep = idx >= 0
        return idx[keep], scores[keep]

    def shortlist(self, query: Query | np.ndarray, floor: str | None = None) -> list[tuple[int, str, float]]:
        """Retrieval only: the top-k (database index, name, score) for a query (or its RGB image), the
        shortlist ``localize`` starts from. Baselines use it to share the retrieval stage."""
        rgb = query.load_image() if isinstance(query, Query) else np.asarray(query)
        if self.cnn is not None and self.config.retrieval.method == "netvlad":
            glob = np.asarray(self.cnn.forward_all(cnn_input(rgb, self.config))["global"], np.float32)
        else:
            glob = self.describer.describe(rgb)
        idx, scores = self.search(glob, floor)
        return [(int(i), self.names[i], float(s)) for i, s in zip(idx, scores)]

    def _coarse_cells(self, i: int) -> CoarseCells:
        """Coarse-level matching input of database image ``i``, through the byte-bounded LRU."""
        return self._coarse.get(
            i,
            lambda: CoarseCells.of(self.store.read_grids(i, coarse_only=True)),
            self.config.matching.coarse_cache_mb * 2**20,
        )

    def with_threads(self, n: int) -> "Localizer":
        """This Localizer with ``num_threads = n``: the same store, database, models and caches (all
        thread-safe), so a second stream of queries in this process starts warm."""
        other = copy.copy(self)
        other.config = self.config.replace(num_threads=n)
        return other

    def _fine_points(self, i: int, m: Matches) -> np.ndarray | None:
        """The matches' 3D points from the store's fine-cell XYZ when that equals the XYZ-map lookup
        (unrefined matches sit on fine cell centres; nearest lookup), else None."""
        if m.db_idx is None or self.config.matching.refine != "none" or self.config.pnp.xyz_interpolation != "nearest":
            return None
        X = self.store.read_fine_xyz(i)
        return None if X is None or len(X) <= (int(m.db_idx.max()) if len(m.db_idx) else -1) else X[m.db_idx]

    # ------------------------------------------------------------------------------ localize
    def localize(self, query: Query, floor: str | None = None) -> LocalizationResult:
        """Never raises for a bad query: returns a 'failed' result with the reason.

        A failure reading the query itself (its image or camera: an InLocError while loading it) is the
        query's: final. Any other (a store file that cannot be read, numba, memory, a library) is not a verdict
        on the query: its record has ``evidence["retry"] = True`` (``inloc.runlog.RETRY``) and a resumed batch
        runs it again."""
        pin_this_thread()  # whichever thread calls (a batch stream, the service): the same sums
        try:
            res = self._localize(query, floor)
        except _QueryProblem as e:
            res = LocalizationResult(query.name, "failed", reason=str(e.args[0]))
        except InLocError as e:
            res = LocalizationResult(query.name, "failed", reason=str(e), evidence={RETRY: True})
        except Exception as e:  # a bug or a library failure must not kill a batch
            res = LocalizationResult(
                query.name,
                "failed",
                reason=f"{type(e).__name__}: {e}",
                evidence={"traceback": traceback.format_exc(limit=5), RETRY: True},
            )
        try:  # the camera of the pixels the pose and inliers refer to (scaled when image.max_side shrank it)
            res.camera = query.working_camera(self.config.image.max_side)
        except InLocError:
            res.camera = None
        res.camera_source = query.camera_source
        return res

    def check_floor(self, floor: str | None) -> None:
        """InLocError naming the database's floors when ``floor`` is not one of them (None: any floor)."""
        floors = sorted({str(f) for f in self.floors})
        if floor is not None and str(floor) not in floors:
            shown = repr(floor) if len(str(floor)) <= 60 else repr(str(floor)[:60]) + "..."
            raise InLocError(f"unknown floor {shown}; this database has {floors}")

    def _localize(self, query: Query, floor: str | None) -> LocalizationResult:
        """The pipeline, one stage per method; ``QueryState`` carries the typed intermediate results."""
        cfg = self.config
        timer = StageTimer()
        t0 = time.perf_counter()
        self.check_floor(floor or cfg.retrieval.restrict_to_floor)
        with timer("load"):
            try:
                rgb, cam = query.load(cfg.image.max_side)  # size checked against the camera; shrunk to max_side
            except InLocError as e:  # the query's own problem (its file or its camera): final
                raise _QueryProblem(e) from None
        with timer("features"):
            grids, glob = self._features(rgb)
        with timer("retrieval"):
            idx, scores = self.search(glob, floor)
        shortlist = [(self.names[i], float(s)) for i, s in zip(idx, scores)]
        if len(idx) == 0:
            return LocalizationResult(
                query.name, "failed", reason="retrieval returned no candidates", timings=timer.timings
            )
        st = QueryState(rgb, cam, grids, idx, scores)
        search = ProgressiveSearch.of(cfg.homography)
        for stage in search.stages(len(idx)):  # the head of the shortlist first, the rest if needed
            self._verify_shortlist(st, stage.n, timer)
            order = self._ranked(st, stage.top)
            with timer("matching"):
                self._fine_matches(st, order)
            with timer("pnp"):
                self._poses(st, order)
            if not search.worth_scoring(
                stage, lambda: [c.evidence() for c in st.candidates(order, self.db, self.config)], cfg.acceptance
            ):
                continue  # no early answer possible: the head's DensePV would be wasted
            with timer("pv"):
                self._densepv(st, order)
            cands = st.candidates(order, self.db, self.config)
            dec = self._decide(cands)
            if search.stops(stage, dec):
                break
        timer.timings["total"] = time.perf_counter() - t0
        res = LocalizationResult(
            query.name,
            "failed",
            candidates=cands,
            shortlist=shortlist,
            evidence={**dec.evidence, "n_verified": int(np.sum(st.n_h >= 0))},
            timings=timer.timings,
        )
        if dec.best_index is None:
            res.reason = dec.reason or "no candidate produced a pose"
            return res
        k = int(order[dec.best_index])
        best, est = cands[dec.best_index], st.poses[k]
        res.pose, res.db_name = best.pose, best.db_name
        if est.ok and est.lifted is not None:
            res.inlier_q_xy = est.q_xy[est.inlier_mask]
            res.inlier_db_xy = st.pnp_in[k].db_xy[est.lifted][est.inlier_mask]
        res.status = "localized" if dec.accepted else "rejected"
        res.reason = None if dec.accepted else dec.reason
        return res

    # ------------------------------------------------------------------------------ stages
    def _features(self, rgb: np.ndarray):
        """(dense grids, global descriptor) of the query (their dense SIFT on ``num_threads`` threads)."""
        return describe_image(rgb, self.config, self.describer, self.cnn, raw=False, threads=self.config.num_threads)

    def _verify_shortlist(self, st: "QueryState", n: int, timer: "StageTimer") -> None:
        """Homography inliers of the first ``n`` shortlisted images not yet verified (``st.n_h``).

        ``rerank_level = "coarse"``: coarse mutual NN, then one homography verification per image.
        ``"fine"`` (paper): coarse-to-fine matches of every image, verified on the fine level.
        """
        cfg = self.config
        todo = [k for k in range(n) if st.n_h[k] < 0]
        if not todo:
            return
        thr = cfg.num_threads
        if cfg.homography.rerank_level != "coarse":

            def fine_verified(k: int) -> int:
                dbg = self.store.read_grids(int(st.idx[k]), fine_float16=True)
                m = match_coarse_to_fine(st.grids, dbg, cfg.matching)
                st.fine[k] = m
                return verify(m, st.grids.image_size, dbg.image_size, len(dbg.fine), cfg.homography).n_inliers

            with timer("matching"):  # matching and verification interleave per image here
                st.n_h[todo] = thread_map(fine_verified, todo, thr)
            return
        with timer("matching"):
            if st.cells is None:
                st.cells = CoarseCells.of(st.grids)
            cells = thread_map(lambda k: self._coarse_cells(int(st.idx[k])), todo, thr)
            pairs = thread_map(lambda c: coarse_mutual_nn_many(st.cells, [c])[0], cells, thr)
            st.coarse.update((k, pr) for k, (pr, _) in zip(todo, pairs))  # the fine level starts from them
        with timer("homography"):

            def inliers(j: int) -> int:
                c, (pr, sim) = cells[j], pairs[j]
                m = coarse_cell_matches(st.grids, pr, c.all_xy, sim)
                return verify(m, st.grids.image_size, c.image_size, c.n_cells, cfg.homography).n_inliers

            st.n_h[todo] = thread_map(inliers, list(range(len(todo))), thr)

    def _ranked(self, st: "QueryState", top: int | None = None) -> np.ndarray:
        """Shortlist positions of the top ``top`` (default ``rerank_top``) verified images, best first."""
        ver = np.flatnonzero(st.n_h >= 0)
        order = ver[np.asarray(rerank(st.scores[ver], st.n_h[ver], self.config.homography), int)]
        return order if top is None else order[:top]

    def _fine_matches(self, st: "QueryState", order: np.ndarray) -> None:
        todo = [int(k) for k in order if int(k) not in st.fine]
        # fine level read as stored (float16 by default): the matcher converts only the cells it compares
        # longest first: the fine level's cost grows with the coarse pairs it starts from
        ms = thread_map(
            lambda k: match_coarse_to_fine(
                st.grids,
                self.store.read_grids(int(st.idx[k]), fine_float16=True),
                self.config.matching,
                st.coarse.get(k),
            ),
            todo,
            self.config.num_threads,
            cost=lambda k: len(st.coarse.get(k, ())),
        )
        st.fine.update(zip(todo, ms))

    def _poses(self, st: "QueryState", order: np.ndarray) -> None:
        """One P3P-LO-RANSAC per candidate (3D from the store's fine-cell XYZ, or the XYZ map)."""
        cfg = self.config

        def pose_of(k: int) -> PoseEstimate:
            m, i = st.fine[k], int(st.idx[k])
            if cfg.pnp.input == "homography_inliers":  # authors: a fresh verification of the fine matches
                d = self.db[i]
                m = inlier_matches(
                    m, st.grids.image_size, (d.camera.width, d.camera.height), self.store.fine_cells(i), cfg.homography
                )
            st.pnp_in[k] = m
            X = self._fine_points(i, m)
            if X is not None:
                return estimate_pose_points(m.q_xy, X, st.camera, cfg.pnp)
            return estimate_pose(m.q_xy, m.db_xy, self.db[i].load_xyz(), st.camera, cfg.pnp)

        todo = [int(k) for k in order if int(k) not in st.poses]
        # longest first: a P3P-LO-RANSAC's cost grows with its matches
        st.poses.update(zip(todo, thread_map(pose_of, todo, cfg.num_threads, cost=lambda k: len(st.fine[k].q_xy))))

    def _densepv(self, st: "QueryState", order: np.ndarray) -> None:
        """DensePV of the candidates' poses; with ``pv.dedup_*`` a pose that agrees with an already scored
        one (same floor) shares its rendering and score instead of being rendered again."""
        cfg = self.config
        if not cfg.pv.enabled:
            return
        todo = [int(k) for k in order if int(k) not in st.pv]
        render, share = dedup_poses(
            todo,
            list(st.pv),
            {k: e.pose for k, e in st.poses.items()},
            {k: self.db[int(st.idx[k])].floor for k in st.poses},
            cfg.pv,
        )
        poses = [st.poses[k].pose for k in render]
        cam = render_camera(st.camera, cfg.pv)
        pvs = verify_candidates(
            st.rgb,
            st.camera,
            poses,
            lambda j: self.points_for(self.db[int(st.idx[render[j]])], poses[j], cam),
            cfg.pv,
            cfg.num_threads,
        )
        st.pv.update(zip(render, pvs))
        for k, rep in share.items():
            st.pv[k] = st.pv[rep]

    def _decide(self, cands: list[CandidateResult]) -> Decision:
        return decide([c.evidence() for c in cands], self.config.acceptance, use_pv=self.config.pv.enabled)

    def localize_batch(
        self,
        queries: Sequence[Query],
        results_path: str | Path | None = None,
        log_path: str | Path | None = None,
        progress: bool = True,
        workers: int = 1,
    ) -> list[LocalizationResult]:
        """Localize many queries: ``inloc.batch.localize_batch`` (one log, resume and results path;
        ``workers`` local streams)."""
        return localize_batch(self, queries, results_path, log_path, progress, workers)
