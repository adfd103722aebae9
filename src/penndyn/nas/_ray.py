"""Ray Tune adapter: the searcher stays in this process as a Tune ``Searcher`` that
proposes configurations centrally; the children train on the cluster's workers.

``pip install 'penndyn[ray]'``, then ``penndyn search ... --ray HOST:PORT`` against an
existing cluster (``ray start --head``). The data set's path must be readable on the
workers (a shared file system, or a single machine).
"""

from __future__ import annotations

import socket

from penndyn.nas._space import SearchError


def check_reachable(address: str, timeout: float = 3.0) -> None:
    host, _, port = address.rpartition(":")
    if not host or not port.isdigit():
        raise SearchError(f"--ray takes HOST:PORT of a Ray cluster's head, got {address!r}")
    try:
        with socket.create_connection((host, int(port)), timeout=timeout):
            pass
    except OSError as exc:
        raise SearchError(f"cannot reach the Ray cluster at {address} ({exc}); start one with "
                          "'ray start --head' or check the address") from None


def run_on_ray(address: str, run, child_fn, child_args, children: str) -> None:
    """Train the children of ``run`` (a ``_SearchRun``) on the Ray cluster at ``address``:
    every rung of a child is a Tune trial, proposed and promoted by ``run`` as the local
    pool's are, so the Ray path trains the same children and writes the same journal."""
    from penndyn.nas._run import Work  # noqa: PLC0415
    check_reachable(address)
    try:
        import ray  # noqa: PLC0415
        from ray import tune  # noqa: PLC0415
        from ray.tune.search import Searcher  # noqa: PLC0415
    except ImportError:
        raise SearchError("--ray needs Ray Tune: pip install 'penndyn[ray]'") from None

    data_path, dof, friction_hidden, seed = child_args

    class CentralSearcher(Searcher):
        """Proposals come from penndyn's searcher; results go back to it and the journal."""

        def __init__(self):
            super().__init__(metric="error_percent", mode="min")
            self.running: dict[str, Work] = {}

        def suggest(self, trial_id: str):
            work = run.next_work()
            if work is None:
                # promotions come from results still running: ask again later
                return None if self.running else Searcher.FINISHED
            self.running[trial_id] = work
            return {"arch": work.arch.to_dict(), "number": work.trial,
                    "budget": run.child_budget(work.rung)}

        def on_trial_complete(self, trial_id: str, result=None, error: bool = False):
            work = self.running.pop(trial_id)
            if error or not result or "error_percent" not in result:
                run.finish(work, None, "the trial failed on Ray (after a retry)")
            else:
                run.finish(work, {"error_percent": result["error_percent"],
                                  "seconds": result.get("seconds", 0.0)})

    def trainable(config):
        import torch  # noqa: PLC0415

        torch.set_num_threads(1)
        number = config["number"]
        return child_fn(data_path, config["arch"], dof, friction_hidden, config["budget"],
                        seed + number, f"{children}/{number:05d}")

    try:
        ray.init(address=address, ignore_reinit_error=True, log_to_driver=False,
                 logging_level="ERROR")
    except Exception as exc:  # noqa: BLE001 - Ray's connection and authentication errors
        raise SearchError(f"cannot join the Ray cluster at {address}: "
                          f"{str(exc).splitlines()[0][:300]}") from None
    try:
        tuner = tune.Tuner(
            tune.with_resources(trainable, {"cpu": 1}),
            # reuse_actors: a worker imports torch and penndyn and loads the data once,
            # not once per trial (Tune's default starts a fresh actor for every trial)
            tune_config=tune.TuneConfig(search_alg=CentralSearcher(), num_samples=-1,
                                        metric="error_percent", mode="min",
                                        reuse_actors=True),
            run_config=tune.RunConfig(
                name="penndyn", storage_path=f"{children}/ray", verbose=0,
                failure_config=tune.FailureConfig(max_failures=1)),
        )
        tuner.fit()
    finally:
        ray.shutdown()
