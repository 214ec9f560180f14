import sys

from slowkinks.cli import main

sys.exit(main())
