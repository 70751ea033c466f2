"""jaxtyping aliases used across the package."""

from jaxtyping import Array, ArrayLike, Float, Int, Real

Scalar = Float[Array, ""]
ScalarLike = Real[ArrayLike, ""]
State = Float[Array, " n"]
Control = Float[Array, " m"]
Disturbance = Float[Array, " d"]
StatusInt = Int[Array, ""]

__all__ = ["Scalar", "ScalarLike", "State", "Control", "Disturbance", "StatusInt"]
