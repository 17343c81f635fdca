"""What every layer of the service shares and that knows none of them: settings, API-key format,
problem details, request limits, metrics, ids and the Celery configuration."""
