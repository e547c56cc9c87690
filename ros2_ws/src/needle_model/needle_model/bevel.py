"""The bevel direction from the rotation joint (``needle_common.contract.bevel_sign``)."""

from needle_common.contract import bevel_sign

__all__ = ['bevel_sign']
