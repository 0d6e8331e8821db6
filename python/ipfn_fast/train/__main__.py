import sys

from ipfn_fast.train.cli import main

sys.exit(main())
