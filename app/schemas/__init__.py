"""Request and response bodies: the OpenAPI contract, by resource (datasets, fits and their result,
trainings, ensembles, operations). Each model's class name is its schema's name in the document."""
