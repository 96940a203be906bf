"""mkdocs hook: docstrings cross-reference in Sphinx roles (:func:`~anticipax.respond`), which
the Markdown renderer leaves as ``:func:<code>~anticipax.respond</code>``; show them as code."""

import re

_ROLE = re.compile(r":(?:func|mod|class|meth|data|attr|exc):<code>~?([^<]*)</code>")


def on_page_content(html, **kwargs):
    return _ROLE.sub(lambda m: f"<code>{m.group(1).rsplit('.', 1)[-1] if '~' in m.group(0) else m.group(1)}</code>", html)
