"""Extended tests on the real scans of a shared data folder, run only when $IPFN_SHARED is set.

``IPFN_SHARED=/path/to/shared python3 -m pytest tests`` includes them; without the variable
this folder is not collected at all, so the default run reports nothing skipped.
"""

import os

collect_ignore_glob = [] if os.environ.get("IPFN_SHARED") else ["test_*.py"]
