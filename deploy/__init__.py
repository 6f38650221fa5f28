"""Running ActProbe elsewhere (``actprobe.deploy``): the fleet security generator
(``actprobe secure init``, ``deploy/secure.py``) beside the deployment files of this folder."""
