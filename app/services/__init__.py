"""What the service does, one module per resource: datasets, fits (with per-subject groups and
their comparison), reports, the ensemble registry and its trainings, jobs (their rows, the
doorbell, the reaper), API keys, idempotent POSTs and the orphan sweep. Routes only call these;
jobs are enqueued only after the transaction that created them commits."""
