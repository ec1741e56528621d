"""The HTTP layer: routes by resource (`routes/`), their dependencies, the request guard, error answers."""
