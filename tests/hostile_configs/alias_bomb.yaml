# billion laughs: 9 levels of 9 aliases, 9^9 values once expanded
source: {plugin: scenario, duration: 1, people: []}
detector: simulated
zoner:
  plugin: vertical-three
  critical_left: &i [&h [&g [&f [&e [&d [&c [&b [&a [lol, lol, lol, lol, lol, lol, lol, lol, lol], *a, *a, *a, *a, *a, *a, *a, *a], *b, *b, *b, *b, *b, *b, *b, *b], *c, *c, *c, *c, *c, *c, *c, *c], *d, *d, *d, *d, *d, *d, *d, *d], *e, *e, *e, *e, *e, *e, *e, *e], *f, *f, *f, *f, *f, *f, *f, *f], *g, *g, *g, *g, *g, *g, *g, *g], *h, *h, *h, *h, *h, *h, *h, *h]
