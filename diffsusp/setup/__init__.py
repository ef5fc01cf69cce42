"""From a config file to a run: the schema of its keys (``schema``), loading, checking and printing a config
(``config``), the size of a request (``budget``) and the one built run every study takes (``build``)."""
