"""What every study shares to write its results: atomic files (``files``), resumable chunk stores
(``store``), the native batch over the devices (``batch``), the files and figure of one simulation
(``report``, ``plots``) and the plan view of a layout (``layout_plots``)."""
