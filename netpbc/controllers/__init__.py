"""The distributed laws, one per module, behind one interface (:class:`Controller`, docs/EXTENDING.md).

=============================  ==================================  ===============
class                          paper                               edge state
=============================  ==================================  ===============
:class:`ArcakDiffusive`        Remark after eq. (17) (Arcak 2007)  ``z`` (E, n)
:class:`ArtificialSpring`      Proposition 1, eqs. (13)-(25)       ``zeta`` (E, n)
:class:`SlotineLiSync`         Corollary 1, eqs. (29)-(32)         none
:class:`BacksteppingSync`      Proposition 2, eqs. (35)-(40)       none
:class:`PassiveOutputSync`     Cor. 1 / Prop. 2 with ``u = -alpha(s)``  none
:class:`AdaptiveSlotineLiSync`  adaptive Cor. 1 (Slotine-Li)     none; agent state ``theta_hat`` (N, p)
:class:`AdaptiveBacksteppingSync`  adaptive Prop. 2               none; agent state ``theta_hat`` (N, p)
=============================  ==================================  ===============

:data:`LAWS` maps each law's ``name`` to its class (scenario files, the CLI); a new law joins it
with ``@register``.
"""

from .adaptive_backstepping_sync import AdaptiveBacksteppingSync
from .adaptive_slotine_li_sync import AdaptiveSlotineLiSync
from .arcak import ArcakDiffusive
from .artificial_spring import ArtificialSpring
from .backstepping_sync import BacksteppingSync
from .base import EXPONENTIAL, LAWS, NON_INCREASING, Controller, law_class, register
from .passive_output_sync import PassiveOutputSync
from .slotine_li_sync import SlotineLiSync

__all__ = ["EXPONENTIAL", "LAWS", "NON_INCREASING", "AdaptiveBacksteppingSync", "AdaptiveSlotineLiSync", "ArcakDiffusive", "ArtificialSpring", "BacksteppingSync",
           "Controller", "PassiveOutputSync", "SlotineLiSync", "law_class", "register"]
