"""The ``racon`` command line: every argparse command, and nothing the library needs.

One module per command group (``bench``, ``db``, ``train``, ``eval``, ``play``, ``export``,
``plot``), assembled by :mod:`.main`; each imports only the standard library at the top, so
``racon --help`` loads neither Warp nor torch. The library (``racon_warp.*`` outside this
package) never imports from here.
"""

from .main import UsageError, build_parser, main, user_message

__all__ = ["UsageError", "build_parser", "main", "user_message"]
