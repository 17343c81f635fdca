"""Helpers the service's tests share: HTTP calls and problems (api), worker and server processes
(processes), hand-built trials and the files they are written to (trials)."""
