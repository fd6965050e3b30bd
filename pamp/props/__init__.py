"""Props the robot interacts with."""

from pamp.props.cart import ShoppingCart, ShoppingCartObservables

__all__ = ["ShoppingCart", "ShoppingCartObservables"]
