"""The BOP format: read (:mod:`.read`), write (:mod:`.write`), record types (:mod:`.types`)
and the whole-folder checker (:mod:`.check`, ``hmapjax check-bop``).

``from hmapjax import bop`` gives the reader's names and the writers it re-exports. This
package stands below synth/, data/ and the stages: it knows the format, nothing else.
"""

from hmapjax.bop.read import *  # noqa: F403
from hmapjax.bop.read import __all__  # noqa: F401
