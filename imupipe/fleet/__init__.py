"""Running one graph over a fleet of logs: where the files live (:mod:`.locations`),
the per-file task a worker runs (:mod:`.task`), who runs it (:mod:`.executors`: a local
process pool or a Dask cluster), what was done (:mod:`.manifest`) and the run as a whole
(:mod:`.fleetrun`). docs/scaling.md describes it from a user's side."""
