"""Example scenarios, installed as package data (``wmr_hil.examples``): see ``wmr_hil.bundled``."""
