"""Vehicle models as data: the :class:`~jaxugv.models.model.Model` type and its registry
(``model``), the thesis UGV and the RK4 step (``dynamics``), the second-order unicycle
(``unicycle``). Nothing below this package knows which vehicle a study uses."""
