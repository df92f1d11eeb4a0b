"""Asset batches and prompt sweeps: a job file, its jobs run by a local or a Ray executor, each
into a folder of its own, and a report over them (docs/batch.md).

- `m3d.batch.jobs`: the job file (prompt lines, JSON lines or TOML), sweeps, validation, job ids;
- `m3d.batch.pipeline`: one job, stage by stage, resumable (the `m3d` commands as processes);
- `m3d.batch.executors`: which jobs run when, on this machine or as Ray tasks;
- `m3d.batch.report`: `results.jsonl` and the offline `index.html`.
"""
