"""The deploy files (units, link set-up, the commented robot config), installed as package data
(``wmr_hil.deploy``) so an installed wheel can print and install them: see ``wmr_hil.bundled``."""
