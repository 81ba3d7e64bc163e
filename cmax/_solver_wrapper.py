"""What :mod:`cmax.driver` asks of a solver, forwarded by the wrappers that change a window's events on their way to
one (:class:`cmax.flicker.FlickerFiltered`, :class:`cmax.rectified.OnRectifiedGrid`,
:class:`cmax.rectified.RectifiedSolver`): without it a wrapped stereo solver lost its reference time and a wrapped
warm start was silently off."""

from __future__ import annotations

__all__ = ["ForwardsSolverTraits"]


class ForwardsSolverTraits:
    """Mixin of a wrapper whose ``solver`` attribute is the wrapped solver: its driver traits are that solver's."""

    solver: object

    @property
    def takes_reference_time(self) -> bool:
        """As the wrapped solver (``cmax.driver`` passes ``reference_t0_s`` then)."""
        return bool(getattr(self.solver, "takes_reference_time", False))

    @property
    def warm_chain(self) -> int:
        """As the wrapped solver (``EgomotionConfig.warm_chain``: ``cmax.driver`` solves each chain's windows in
        order and passes ``previous`` then)."""
        return int(getattr(self.solver, "warm_chain", 0))
