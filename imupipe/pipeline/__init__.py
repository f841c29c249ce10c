"""The engine: schemas, batches, graph loading and checks, and the executor."""
