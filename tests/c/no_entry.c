/* A shared library that is not a reverie plugin: it exports no rv_plugin_entry. */
int not_a_plugin(void) { return 42; }
