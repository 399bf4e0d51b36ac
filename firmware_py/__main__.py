from firmware_py.kernel.process import limit_blas_threads

limit_blas_threads()

import sys  # noqa: E402

from firmware_py.tools.cli import main  # noqa: E402

sys.exit(main())
