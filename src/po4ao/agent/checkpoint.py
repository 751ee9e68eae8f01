"""PO4AO's agent, saved and restored: what a checkpoint holds, and the checks that refuse one that does not fit.

:class:`AgentCheckpoint` is a base of :class:`po4ao.agent.PO4AOAgent`; it reads the agent's
attributes (``cfg``, ``grid``, ``training``, ``controller``, ``slot``, the buffers, ``noise``,
``loop``, the guards) and writes nothing else.
"""

from __future__ import annotations

import torch

from ..runs import CheckpointError, load_checkpoint_file

__all__ = ["AgentCheckpoint", "CHECKPOINT_VERSION"]

CHECKPOINT_VERSION = 2
"""Version 2: one agent for every mode (slot, controller and training states); another version is refused."""


class AgentCheckpoint:
    """Checkpointing of :class:`po4ao.agent.PO4AOAgent` (a base class: it holds no state of its own)."""

    def _arch(self) -> dict:
        c = self.cfg
        return {
            "n_history": c.mdp.n_history,
            "filters": c.nn.filters,
            "ensemble_size": c.nn.ensemble_size,
            "grid": list(self.grid.shape),
            "n_valid": self.grid.n_valid,
            "policy_skip": c.nn.policy_skip,
            "episode_length": c.rl.episode_length,
            "plant_delay_frames": self.plant_delay,
        }

    def state_dict(self) -> dict:
        """Everything needed to continue the run (see :meth:`load_checkpoint`)."""
        return {
            "version": CHECKPOINT_VERSION,
            "episode": self.episode,
            "trained": self.trained,
            "seed": self.seed,
            "gain": self.gain,
            "n_modes": self.n_modes,
            "mode": self.mode,
            "arch": self._arch(),
            "trainer": self.training.trainer_state(),
            "controller": {"flat": self.controller.flat.clone(), "version": self.controller.version},
            "slot": self.slot.state_dict(),
            "warmup_buffer": self.warmup_buffer.state_dict(),
            "replay_buffer": self.replay_buffer.state_dict(),
            "noise": self.noise.get_state(),
            "loop": self.loop.get_state(),
            "realtime": {
                "guard": self.guard.state_dict() if self.guard is not None else None,
                "warm_levels": list(self._warm_levels),
                "rejected_version": self.rejected_version,
                "swaps": dict(self.swaps),
                "trainer_failures": getattr(self.training, "failures", 0),
                "respawns": getattr(self.training, "respawns", 0),
                "path_guard": self.path_guard.state_dict() if self.path_guard is not None else None,
            },
        }

    def save_checkpoint(self) -> None:
        if self.run_dir is None:
            raise RuntimeError("no run directory to checkpoint into")
        self.run_dir.save_checkpoint(self.state_dict())

    def _check_arch(self, d: dict, path) -> None:
        if d.get("version") != CHECKPOINT_VERSION:
            raise CheckpointError(
                f"{path}: checkpoint version {d.get('version')} != {CHECKPOINT_VERSION} "
                "(written by another po4ao version)"
            )
        mine, theirs = self._arch(), d.get("arch", {})
        diff = {k: (theirs.get(k), v) for k, v in mine.items() if theirs.get(k) != v}
        if diff:
            desc = ", ".join(f"{k}: checkpoint {a} vs run {b}" for k, (a, b) in diff.items())
            raise CheckpointError(f"{path}: checkpoint does not match this run ({desc})")

    def load_checkpoint(self, path, resume: bool = True) -> None:
        """Load a checkpoint.

        ``resume=True`` restores everything (continue the same run; bit-identical in sync
        mode on a plant with ``get_state``); ``resume=False`` takes only the trained models
        and the buffers (``--pretrained``): the warm-up is skipped and the loaded policy is
        published as the first version.
        """
        d = load_checkpoint_file(path)
        self._check_arch(d, path)
        try:
            self._load(d, resume, path)
        except CheckpointError:
            raise
        except KeyError as e:
            raise CheckpointError(
                f"{path}: checkpoint has no {e.args[0]!r} entry (incomplete or from another program)"
            ) from None
        except (RuntimeError, ValueError, TypeError, IndexError, AttributeError) as e:
            raise CheckpointError(f"{path}: checkpoint content does not load ({type(e).__name__}: {e})") from None

    def _load(self, d: dict, resume: bool, path) -> None:
        bad = [
            n for n, t in d["trainer"]["policy"].items() if t.is_floating_point() and not bool(torch.isfinite(t).all())
        ]
        bad += ["controller weights"] if resume and not bool(torch.isfinite(d["controller"]["flat"]).all()) else []
        if bad:
            raise CheckpointError(f"{path}: non-finite (NaN/Inf) policy weights in {', '.join(bad)}; refused")
        self.training.load_trainer_state(d["trainer"])
        self.warmup_buffer.load_state_dict(d["warmup_buffer"], "warm-up buffer")
        self.replay_buffer.load_state_dict(d["replay_buffer"], "replay buffer")
        policy_flat = self.layout.flatten(d["trainer"]["policy"])
        self.trained = bool(d["trained"])
        rt = d.get("realtime") or {}
        self._warm_levels = list(rt.get("warm_levels", []))
        if self.path_guard is not None:
            self.path_guard.load_state_dict(rt.get("path_guard"))
        if resume:
            self.episode = int(d["episode"])
            self.noise.set_state(d["noise"])
            self.loop.set_state(d["loop"])
            self.controller.load_flat(d["controller"]["flat"], version=d["controller"]["version"])
            self.slot.load_state_dict(d["slot"])
            self.rejected_version = int(rt.get("rejected_version", 0))
            if (
                self.guard is not None
                and rt.get("guard") is not None
                and (not self._guard_ref_given or self.rt.guard_follow)
            ):  # a followed level outlives a resume
                self.guard.load_state_dict(rt["guard"])
        else:
            if not self.trained:
                raise CheckpointError(f"{path}: the pretrained run has not finished its warm-up")
            self.episode = self.cfg.rl.warmup_episodes
            self.slot.write(policy_flat, self.slot.version + 1)
        self.training.min_version = max(self.controller.version, self.rejected_version)
