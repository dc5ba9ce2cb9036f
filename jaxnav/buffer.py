"""A disk-backed buffer of observation groups, keyed by episode.

A group is a nested dict of numpy-compatible arrays with fixed shapes and dtypes (the
first group added sets the schema), e.g. memory tokens (Q, D), goal (2,), chain
(G, K+1, 24, 3), rewards (G,), old log-probs (G,). Groups are packed as records of one
structured dtype into shards of `shard_groups` records; each shard is one .npy file,
written to a temporary name and moved into place with os.replace, and read back through
np.memmap. RAM holds one shard's write cache and a small index.

Only the latest `capacity_episodes` finished episodes are kept, "latest" by the order in which
they are closed (`close`, as they end); an open episode (groups added, not closed yet) does not
count and is kept until `discard_open` drops it (a collection has at most one per env, so memory
stays bounded). Groups of an evicted episode that arrive later are dropped, and
a shard file is deleted once all its groups are evicted (a shard listed in the latest
`state_dict` snapshot only by `release` after the next one, so that the snapshot on disk stays
loadable until the next is written).
"""
from __future__ import annotations

from pathlib import Path
from typing import Iterator

import jax
import numpy as np
from flax import traverse_util

from jaxnav.fileio import atomic_write

_SEP = "/"
_PREFIX = "shard_"


def _flatten(group) -> dict[str, np.ndarray]:
    return {k: np.asarray(v) for k, v in traverse_util.flatten_dict(group, sep=_SEP).items()}


def as_generator(rng) -> np.random.Generator:
    """A numpy Generator from an int seed, a Generator, or a jax PRNG key."""
    if isinstance(rng, np.random.Generator):
        return rng
    if isinstance(rng, (int, np.integer)):
        return np.random.default_rng(int(rng))
    if jax.dtypes.issubdtype(rng.dtype, jax.dtypes.prng_key):
        rng = jax.random.key_data(rng)
    return np.random.default_rng(np.asarray(rng, np.uint32).ravel())


class GroupBuffer:
    """Groups on disk in `directory`, the latest `capacity_episodes` closed episodes kept.

    A new buffer does not read `directory`: call `load(state)` to resume, or `clear()`.
    Don't add groups while iterating `sample_minibatches`.
    """

    def __init__(self, directory, capacity_episodes: int = 128, shard_groups: int = 256):
        self.directory = Path(directory)
        self.directory.mkdir(parents=True, exist_ok=True)
        self.capacity_episodes = capacity_episodes
        self.shard_groups = shard_groups
        self._reset()

    def _reset(self):
        self._dtype: np.dtype | None = None
        self._shards: list[tuple[str, np.ndarray]] = []  # (file name, episode per row)
        self._maps: dict[str, np.ndarray] = {}
        self._cache: np.ndarray | None = None
        self._cache_episodes = np.zeros(self.shard_groups, np.int64)
        self._n = 0  # rows used in the cache
        self._live: dict[int, None] = {}  # live episode ids, oldest first
        self._closed: dict[int, None] = {}  # the closed ones (live or with no groups), in close order
        self._evicted: set[int] = set()
        self._next_shard = 0
        self._pinned: set[str] = set()  # shards of the latest snapshot
        self._graveyard: list[str] = []  # evicted pinned shards, released after the next snapshot
        self._releasable: list[str] = []  # listed only by a superseded snapshot: `release` deletes them
        self._index: tuple[np.ndarray, np.ndarray] | None = None  # (source, row) per group

    # -- writing ------------------------------------------------------------------------

    def add(self, group, episode: int) -> None:
        """Add one group (nested dict of arrays) of `episode`."""
        self.add_batch(jax.tree.map(lambda x: np.asarray(x)[None], group), [episode])

    def add_batch(self, groups, episodes) -> None:
        """Add n groups: `groups` with a leading axis n on every leaf, `episodes` (n,)."""
        flat = _flatten(groups)
        episodes = np.asarray(episodes, np.int64).reshape(-1)
        self._check_schema(flat, len(episodes))
        idx = np.flatnonzero([self._admit(int(e)) for e in episodes])
        while idx.size:
            take, idx = idx[: self.shard_groups - self._n], idx[self.shard_groups - self._n :]
            rows = slice(self._n, self._n + take.size)
            for name, leaf in flat.items():
                self._cache[name][rows] = leaf[take]
            self._cache_episodes[rows] = episodes[take]
            self._n += take.size
            if self._n == self.shard_groups:
                self.flush()
        self._index = None

    def _check_schema(self, flat, n):
        if self._dtype is None:
            self._dtype = np.dtype([(k, v.dtype, v.shape[1:]) for k, v in flat.items()])
            self._cache = np.zeros(self.shard_groups, self._dtype)
        if set(flat) != set(self._dtype.names):
            raise ValueError(f"group keys {sorted(flat)} != {sorted(self._dtype.names)}")
        for k, v in flat.items():
            if v.shape != (n,) + self._dtype[k].shape:
                raise ValueError(f"{k}: shape {v.shape[1:]} != {self._dtype[k].shape} (n={n})")

    def _admit(self, episode: int) -> bool:
        if episode in self._evicted:
            return False
        self._live[episode] = None
        return True

    def close(self, episodes) -> None:
        """Mark ``episodes`` finished, in order; beyond `capacity_episodes` closed ones the
        earliest closed are evicted."""
        for e in (int(e) for e in np.asarray(episodes, np.int64).reshape(-1)):
            if e not in self._evicted:
                self._closed[e] = None
        self._evict([e for e in list(self._closed)[: max(len(self._closed) - self.capacity_episodes, 0)]])

    def discard_open(self) -> None:
        """Drop every episode not closed (e.g. those still running when a collection ends)."""
        self._evict([e for e in self._live if e not in self._closed])

    def _evict(self, episodes: list[int]) -> None:
        if not episodes:
            return
        for e in episodes:
            self._live.pop(e, None)
            self._closed.pop(e, None)
            self._evicted.add(e)
        self._drop_dead_shards()

    def _alive(self, episodes: np.ndarray) -> np.ndarray:
        return np.isin(episodes, np.fromiter(self._live, np.int64, len(self._live)))

    def _drop_dead_shards(self):
        keep = []
        for name, eps in self._shards:
            if self._alive(eps).any():
                keep.append((name, eps))
            else:
                self._maps.pop(name, None)
                if name in self._pinned:
                    self._graveyard.append(name)
                else:
                    (self.directory / name).unlink()
        self._shards = keep
        self._index = None

    def flush(self) -> None:
        """Write the cached groups as a shard (atomically); a no-op when none are cached."""
        if self._n == 0:
            return
        episodes = self._cache_episodes[: self._n].copy()
        if self._alive(episodes).any():
            name = f"{_PREFIX}{self._next_shard:06d}.npy"
            atomic_write(self.directory / name, lambda f: np.save(f, self._cache[: self._n]))
            self._shards.append((name, episodes))
            self._next_shard += 1
        self._n = 0
        self._index = None

    def clear(self) -> None:
        """Forget every group and delete this buffer's files in `directory`."""
        for path in self.directory.glob(_PREFIX + "*"):
            path.unlink()
        self._reset()

    # -- reading ------------------------------------------------------------------------

    def _live_index(self) -> tuple[np.ndarray, np.ndarray]:
        """(source, row) of every live group; source -1 is the write cache."""
        if self._index is None:
            parts = [(i, eps) for i, (_, eps) in enumerate(self._shards)]
            parts.append((-1, self._cache_episodes[: self._n]))
            rows = [np.flatnonzero(self._alive(eps)) for _, eps in parts]
            src = [np.full(r.size, i, np.int64) for (i, _), r in zip(parts, rows)]
            self._index = (np.concatenate(src), np.concatenate(rows))
        return self._index

    def __len__(self) -> int:
        return int(self._live_index()[0].size)

    @property
    def episodes(self) -> list[int]:
        """Live episode ids, oldest first."""
        return list(self._live)

    def _records(self, source: int) -> np.ndarray:
        if source < 0:
            return self._cache
        name = self._shards[source][0]
        if name not in self._maps:
            self._maps[name] = np.load(self.directory / name, mmap_mode="r")
        return self._maps[name]

    def _names(self, keys) -> tuple[str, ...]:
        """The stored fields of the top-level group keys ``keys`` (a sequence; None: all)."""
        names = self._dtype.names
        if keys is None:
            return names
        if isinstance(keys, str):
            raise TypeError(f"keys must be a sequence of group keys, got the string {keys!r}")
        held = {n.split(_SEP, 1)[0] for n in names}
        if unknown := set(keys) - held:
            raise KeyError(f"no group key {sorted(unknown)} in the buffer; it holds {sorted(held)}")
        return tuple(n for n in names if n.split(_SEP, 1)[0] in keys)

    def get(self, indices, keys=None) -> dict:
        """Groups at `indices` (into 0..len-1, oldest first), stacked: a nested dict of
        arrays with a leading axis len(indices); only the group keys ``keys`` (None: all)."""
        src_all, row_all = self._live_index()
        indices = np.asarray(indices, np.int64)
        if indices.size and (indices.min() < 0 or indices.max() >= src_all.size):
            raise IndexError(f"indices out of range for {src_all.size} groups")
        src, rows = src_all[indices], row_all[indices]
        dtype = self._dtype
        flat = {n: np.empty((indices.size, *dtype[n].shape), dtype[n].base) for n in self._names(keys)}
        for s in np.unique(src):
            sel = src == s
            records = self._records(int(s))[rows[sel]] if keys is None else self._records(int(s))
            for n, out in flat.items():
                out[sel] = records[n] if keys is None else records[n][rows[sel]]
        return traverse_util.unflatten_dict(flat, sep=_SEP)

    def layout(self, *lead: int, keys=None) -> dict | None:
        """What `get` returns (for the same ``keys``), as `jax.ShapeDtypeStruct`s with the leading axes
        ``lead`` instead of the groups'; None until the first group is added (its keys and shapes set
        the layout)."""
        dtype = self._dtype
        if dtype is None:
            return None
        flat = {k: jax.ShapeDtypeStruct((*lead, *dtype[k].shape), dtype[k].base) for k in self._names(keys)}
        return traverse_util.unflatten_dict(flat, sep=_SEP)

    def num_minibatches(self, batch_groups: int) -> int:
        return -(-len(self) // batch_groups)

    def sample_minibatches(self, rng, batch_groups: int, epochs: int = 1, keys=None) -> Iterator[dict]:
        """Shuffled minibatches of `batch_groups` groups, `num_minibatches` per epoch.

        Each epoch visits every group once in a fresh permutation; the last minibatch is
        filled up by wrapping around that permutation, so all have the same shape.
        rng: int seed, numpy Generator or jax key (deterministic given a seed or key).
        keys: the group keys to read (None: all).
        """
        n = len(self)
        if n == 0:
            raise ValueError("the buffer is empty")
        gen = as_generator(rng)
        nb = self.num_minibatches(batch_groups)
        for _ in range(epochs):
            perm = np.resize(gen.permutation(n), nb * batch_groups)
            for b in range(nb):
                yield self.get(perm[b * batch_groups : (b + 1) * batch_groups], keys)

    # -- resuming -----------------------------------------------------------------------

    def state_dict(self) -> dict:
        """A JSON-serialisable snapshot; flushes the write cache first. Once it is persisted,
        `release` deletes the evicted shards that only the previous snapshot listed."""
        self.flush()
        self._releasable += self._graveyard
        self._graveyard = []
        self._pinned = {name for name, _ in self._shards}
        schema = None
        if self._dtype is not None:
            fields = [(k, self._dtype[k]) for k in self._dtype.names]
            schema = [[k, f.base.str, list(f.shape)] for k, f in fields]
        return {
            "version": 2,
            "capacity_episodes": self.capacity_episodes,
            "shard_groups": self.shard_groups,
            "schema": schema,
            "shards": [[name, eps.tolist()] for name, eps in self._shards],
            "live": list(self._live),
            "closed": list(self._closed),
            "evicted": sorted(self._evicted),
            "next_shard": self._next_shard,
        }

    def release(self) -> None:
        """Deletes the shards no snapshot since the latest `state_dict` needs."""
        for name in self._releasable:
            (self.directory / name).unlink(missing_ok=True)
        self._releasable = []

    def load(self, state: dict) -> None:
        """Restore a `state_dict` snapshot over the files in `directory`; shard files it
        does not list (written later, or left half-written) are deleted."""
        self.capacity_episodes = state["capacity_episodes"]
        self.shard_groups = state["shard_groups"]
        self._reset()
        names = [name for name, _ in state["shards"]]
        missing = [n for n in names if not (self.directory / n).exists()]
        if missing:
            raise FileNotFoundError(f"buffer shards missing from {self.directory}: {missing}")
        for path in self.directory.glob(_PREFIX + "*"):
            if path.name not in names:
                path.unlink()
        if state["schema"] is not None:
            self._dtype = np.dtype([(k, np.dtype(s), tuple(sh)) for k, s, sh in state["schema"]])
            self._cache = np.zeros(self.shard_groups, self._dtype)
        self._shards = [(name, np.asarray(eps, np.int64)) for name, eps in state["shards"]]
        self._live = dict.fromkeys(int(e) for e in state["live"])
        self._closed = dict.fromkeys(int(e) for e in state.get("closed", state["live"]))  # version 1: all closed
        self._evicted = {int(e) for e in state["evicted"]}
        self._next_shard = state["next_shard"]
        self._pinned = set(names)
