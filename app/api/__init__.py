"""The HTTP layer: one route module per resource (routes/) and the request dependencies (deps).
Routes parse the request and call app/services; they hold no logic of their own."""
