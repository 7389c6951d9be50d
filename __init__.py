"""Fabrica: illustrative medical volume rendering for Blender (extension package root)."""
from . import addon, operators

register, unregister = addon.registrar((addon, operators))  # operators are unregistered first
