// Boots Foxglove Studio's own <App> (the @foxglove/studio-base bundle, which puts its exports on
// window) the way its web build does, but with in-memory settings and an in-memory layout store that
// holds /layout.json as layout "dualbeacon". studio.mjs opens it with
// ?ds=remote-file&ds.url=/run.mcap&layoutId=dualbeacon.
/* global React, ReactDOM, App, initI18n, McapLocalDataSourceFactory, RemoteDataSourceFactory */
const h = React.createElement;

class MemoryAppConfiguration {
  constructor(values) { this.values = new Map(Object.entries(values)); this.listeners = new Map(); }
  get(key) { return this.values.get(key); }
  async set(key, value) {
    this.values.set(key, value);
    for (const cb of this.listeners.get(key) ?? []) cb(value);
  }
  addChangeListener(key, cb) {
    if (!this.listeners.has(key)) this.listeners.set(key, new Set());
    this.listeners.get(key).add(cb);
  }
  removeChangeListener(key, cb) { this.listeners.get(key)?.delete(cb); }
}

class MemoryLayoutStorage {
  constructor(layouts) { this.layouts = new Map(layouts.map((l) => [l.id, l])); }
  async list() { return [...this.layouts.values()]; }
  async get(_namespace, id) { return this.layouts.get(id); }
  async put(_namespace, layout) { this.layouts.set(layout.id, layout); return layout; }
  async delete(_namespace, id) { this.layouts.delete(id); }
  async importLayouts() {}
  async migrateUnnamespacedLayouts() {}
}

async function boot() {
  const data = await (await fetch("/layout.json")).json();
  const layout = {
    id: "dualbeacon", name: "dualbeacon fleet", permission: "CREATOR_WRITE",
    baseline: { data, savedAt: new Date(0).toISOString() }, working: undefined, syncInfo: undefined,
  };
  await initI18n();
  const app = h(App, {
    deepLinks: [window.location.href],
    appConfiguration: new MemoryAppConfiguration({ timezone: "UTC", "telemetry.telemetryEnabled": false,
                                                   "telemetry.crashReportingEnabled": false }),
    dataSources: [new McapLocalDataSourceFactory(), new RemoteDataSourceFactory()],
    layoutStorage: new MemoryLayoutStorage([layout]),
    extensionLoaders: [],
    enableGlobalCss: true,
    enableLaunchPreferenceScreen: false,
  });
  ReactDOM.render(app, document.getElementById("root"));
}
boot().catch((err) => { console.error("boot failed: " + err.stack); });
