"""The Celery worker: its app (celery_app), the registered tasks that claim a job, run it under a
lease and finish it (tasks), the lease itself (lease), and the two jobs, a fit (fit) and a training
(train), which know nothing of each other nor of Celery."""
