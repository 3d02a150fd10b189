// The view test's browser (tests/tests/view.rs): opens the live view in headless Chromium,
// waits until the page is connected, has its robot and has drawn frames of the samples,
// then prints what it shows (JSON) and saves a screenshot.
// Usage: node check-page.mjs URL SCREENSHOT.png [CHROMIUM]
import puppeteer from 'puppeteer-core';

const [url, screenshot, executablePath = '/usr/bin/chromium'] = process.argv.slice(2);
const browser = await puppeteer.launch({
  executablePath,
  headless: true,
  args: ['--no-sandbox', '--use-angle=swiftshader', '--enable-unsafe-swiftshader'],
});
const errors = [];
try {
  const page = await browser.newPage();
  page.on('pageerror', (e) => errors.push(String(e)));
  page.on('console', (m) => { if (m.type() === 'error') errors.push(m.text()); });
  await page.setViewport({ width: 1280, height: 800 });
  await page.goto(url, { waitUntil: 'load' });
  await page.waitForFunction(
    () => window.vocamView && window.vocamView.connected && window.vocamView.robotLoaded
      && window.vocamView.framesDrawn >= 10 && window.vocamView.shownAngles.length > 0,
    { timeout: 60000 });
  const shown = await page.evaluate(() => ({
    connected: window.vocamView.connected,
    samples: window.vocamView.samples,
    seq: Number(document.getElementById('seq').textContent),
    table: [...document.querySelectorAll('#joints td.q')].map((td) => Number(td.dataset.value)),
    model: window.vocamView.shownAngles,
    sampleSeq: window.vocamView.last.state_seq,
    sampleQ: window.vocamView.last.q,
    processes: window.vocamView.last.processes.map((p) => p.name),
  }));
  await page.screenshot({ path: screenshot });
  console.log(JSON.stringify({ ...shown, errors }));
} finally {
  await browser.close();
}
