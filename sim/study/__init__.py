"""Controller gain studies: many closed-loop episodes over gains × scenarios (``align-ctrl study``
and ``align-ctrl tune``); each module's docstring says its part."""
