"""The live model's inadequacy flag in the GUI: read from the data shown (the recorded columns
``model_adequacy`` and ``model_misfit_sigma``, :func:`app.services.adequacy.flag_of_columns`),
shown as the model panel's banner and as marks on the time plots."""
from __future__ import annotations

from ..services.adequacy import flag_of_columns
from .buffers import ColumnStore

__all__ = ["AdequacyView"]


class AdequacyView:
    """Keeps the banner of ``panel`` (``ModelPanel.show_adequacy``) and the marks of ``plots``
    (``LivePlots.set_adequacy``) in step with a store as rows arrive; rows already looked at
    are not looked at again until a flag is found."""

    def __init__(self, plots, panel):
        self.plots, self.panel = plots, panel
        self.flag: tuple[float, float, float] | None = None
        self._rows = 0

    def reset(self) -> None:
        """A new run (or none) is shown: no flag, no banner, no marks."""
        self.flag, self._rows = None, 0
        self.panel.show_adequacy(None)
        self.plots.set_adequacy(None)

    def update(self, store: ColumnStore | None) -> None:
        """Look at the rows of ``store`` added since the last call."""
        if store is None or not len(store) or not store.has("model_adequacy"):
            return
        n = len(store)
        if self.flag is None:
            if not (store.column("model_adequacy")[self._rows:n] >= 1.0).any():
                self._rows = n
                return
            flag = flag_of_columns(store.column("time"), store.column("model_adequacy"),
                                   store.column("model_misfit_sigma"))
            if flag is None:
                return
            self.plots.set_adequacy(flag[:2])
            self.flag = flag
        since, flagged, _ = self.flag
        self.flag = (since, flagged, store.last("model_misfit_sigma"))
        self.panel.show_adequacy(self.flag, t0=float(store.column("time")[0]))
