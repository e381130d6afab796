"""The shipped configs (package data): `dstr configs` lists them, `--config NAME` loads one."""
