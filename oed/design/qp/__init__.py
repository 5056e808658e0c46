"""The convex QP of one successive-QP iteration and its backends."""
